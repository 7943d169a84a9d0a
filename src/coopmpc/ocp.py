"""The finite-horizon optimal control problem of eqs. (mpc_minimazation)-(mpc_terminal_set).

Transcription: direct multiple shooting over ``N = T_p / h`` intervals, inputs
piecewise constant over each sampling period, an explicit Runge-Kutta (RK4)
integrator with ``rk_substeps`` substeps per interval for the predictions.
Decision variables are ordered stage by stage, ``w = [x_0, u_0, x_1, u_1, ..., x_N]``,
and the constraints likewise (``x_0 - x(t_i)``, then per stage the gap
``x_{k+1} - F(x_k, u_k)`` and the path constraints of ``x_{k+1}``), the layout that
structure-exploiting solvers expect.

Cost: ``h * sum_k F(e_k, u_k) + V(e_N)`` with the running cost of eq.
(terminal_cost) ``F = e^T Q e + (u - u_ref)^T R (u - u_ref)``; ``u_ref`` is the
holding wrench ``u_des`` (``input_cost: offset``) or zero (``absolute``, the paper as
printed).

Collision constraints: with ``collision_decay: gamma`` the separation h of every
collision pair must satisfy ``h(x_{k+1}) >= (1 - gamma) h(x_k)`` along the horizon,
from the measured state on (a discrete-time control barrier function, as in Zeng,
Zhang and Sreenath, "Safety-critical MPC with discrete-time control barrier
functions", 2021). It implies ``h >= 0`` at every node and limits the speed of
approach to an obstacle to what the short horizon can still brake; without it
(``null``) the plain ``h(x_k) >= 0`` of the paper is used. The path constraints are
also checked at the interior RK4 substep states (and in the middle of every substep with
``OcpConfig.midpoints``), and tightened by ``backoff``.

Terminal cost ``V = e^T P e`` with P either the discrete Riccati matrix of the system
linearised at the goal (``P: riccati``, see :func:`riccati_terminal_weight`), or as
given; an optional terminal set ``e^T P e <= terminal_alpha``.

Runtime parameters. The NLP is symbolic in ``p`` (:class:`ParameterLayout`): the
measured state, the reference the cost tracks at every node (``x_ref``, ``u_ref``: the goal
``x_des`` and its holding wrench when regulating, or a guide's reference, see
:meth:`OptimalControlProblem.set_reference`), the terminal weight ``P``, the
weights, the object's inertial parameters theta, the barrier's gamma and every
obstacle's centre, velocity and inverse shape; the obstacles' centres are predicted
along the horizon, ``c + v tau``. The bounds are numbers passed with each solve. So a
new goal, obstacle, load, weight or bound (:meth:`OptimalControlProblem.set_goal`,
``set_obstacles``, ``set_parameters``) changes numbers only: the generated code, and
its cache key, depend on the structure alone (:class:`OcpConfig`: the team, the number
of obstacles, the horizon, the collision formulation). ``OcpConfig.parametric = False``
compiles the situation in as constants instead (one compile per situation).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Literal

import casadi as ca
import numpy as np
import scipy.linalg

from coopmpc.constraints import (
    COLLISION_KINDS,
    OBSTACLE_ENV,
    CollisionMethod,
    ConstraintSet,
    Limits,
    bound_scale,
    input_bounds,
    input_constraints,
    margin_cap,
    obstacle_env,
    state_constraints,
)
from coopmpc.object import OBJECT_PARAMETERS
from coopmpc.system import CALL_DERIVATIVES, System

#: how the RK4 step's derivatives are formed: ``exact`` (f's Jacobian at every stage, the
#: derivative of the step itself) or ``frozen`` (f's Jacobian at each substep's start only:
#: :func:`frozen_sensitivities`)
Sensitivities = Literal["exact", "frozen"]


def one_sweep(n: int) -> dict:
    """Options of a Jacobian in n columns (a transcription's, over its decision variables) that
    seed all its directions in one sweep. CasADi seeds at most 64 per sweep by default, and
    each sweep evaluates again the derivative of every call its seeds reach: the large teams'
    stage-wise colourings need more than 64, so tiago-3-table's linearisation evaluated 4 RK4
    Jacobians for its 3 intervals and 12 state-constraint Jacobians for its 9 calls (6 check
    points and the barrier's h(x_k) at 3 nodes)."""
    return {"max_num_dir": int(n)}


def rk4_step(
    f: ca.Function,
    h: float,
    substeps: int,
    sym: type = ca.SX,
    midpoints: bool = False,
    sensitivities: Sensitivities = "exact",
) -> ca.Function:
    """F(x, u) -> (x_next, x_sub): the state after h under constant u by ``substeps`` RK4 steps.

    ``x_sub`` holds the states at the interior substep ends (nx x substeps-1), where the OCP
    checks the path constraints between the shooting nodes as well; with ``midpoints`` also
    the state in the middle of every substep, in time order (nx x 2 substeps-1: the check
    points ``j h / (2 substeps)``, j = 1..2 substeps - 1), by the cubic Hermite interpolant of
    the substep's ends and their derivatives, ``(x_a + x_b) / 2 + dt / 8 (f(x_a) - f(x_b))``
    (one more evaluation of f per interval, for the derivative at its end). With
    ``sym=ca.MX`` f stays a function call, so derivatives of F are chained through
    the derivatives of f instead of being expanded (much smaller generated code).
    Inputs of f after ``(x, u)`` (the parameters theta of ``System.f_param``) are passed on.
    ``sensitivities="frozen"`` (MX only) gives F the Jacobian of :func:`frozen_sensitivities`.
    """
    if sensitivities == "frozen" and sym is not ca.MX:
        raise ValueError("rk4_step: frozen sensitivities need sym=ca.MX (SX inlines f and its derivatives)")
    x = sym.sym("x", f.size1_in(0))
    u = sym.sym("u", f.size1_in(1))
    extra = [sym.sym(f.name_in(k), f.size1_in(k)) for k in range(2, f.n_in())]
    dt = h / substeps
    xk, k1 = x, f(x, u, *extra)
    interior = []
    for j in range(substeps):
        k2 = f(xk + dt / 2 * k1, u, *extra)
        k3 = f(xk + dt / 2 * k2, u, *extra)
        k4 = f(xk + dt * k3, u, *extra)
        x_end = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        k1_end = f(x_end, u, *extra) if midpoints or j < substeps - 1 else None
        if midpoints:
            interior.append((xk + x_end) / 2 + dt / 8 * (k1 - k1_end))
        if j < substeps - 1:
            interior.append(x_end)
        xk, k1 = x_end, k1_end
    x_sub = ca.horzcat(*interior) if interior else sym.zeros(x.shape[0], 0)
    names = ["x", "u"] + [f.name_in(k) for k in range(2, f.n_in())]
    # its derivative in one sweep of its inputs' directions: each sweep evaluates f's
    # Jacobian anew at every stage (the 8-agent team's 69 directions took two)
    sweep = one_sweep(sum(a.shape[0] for a in (x, u, *extra))) if sym is ca.MX else {}
    F = ca.Function("F", [x, u, *extra], [xk, x_sub], names, ["x_next", "x_sub"], sweep)
    if sensitivities == "exact":
        return F
    jac = frozen_sensitivities(f, F, dt, substeps, midpoints)
    options = {**CALL_DERIVATIVES, "custom_jacobian": jac}
    return ca.Function("F", [x, u, *extra], [xk, x_sub], names, ["x_next", "x_sub"], options)


def frozen_sensitivities(
    f: ca.Function, F: ca.Function, dt: float, substeps: int, midpoints: bool
) -> ca.Function:
    """A custom Jacobian for the RK4 step F of :func:`rk4_step`: f's Jacobian evaluated once per
    substep, at its start, instead of at its four stages.

    Over a substep from x_a, the sensitivity S = dx/d(x_0, u, theta) is carried by RK4 on the
    variational equation with f's Jacobian ``[A B Theta]`` frozen at x_a,
    ``S' = A S + [0 B Theta]`` (acados' integrators reuse their Jacobian across stages the same
    way). Exact where f is linear; otherwise off by O(dt) of the change of f's Jacobian over
    a substep, while F's value is untouched: a step with these derivatives is an inexact
    Newton step, whose fixed points still satisfy the dynamics exactly. A substep's middle
    (``midpoints``) takes the Hermite interpolant's derivative with A frozen alike. One
    Jacobian of f per substep instead of four: what ``rti``'s linearisation of the large teams
    is made of (docs/solvers.md).
    """
    names = [F.name_in(k) for k in range(F.n_in())]
    args = [ca.MX.sym(n, F.sparsity_in(k)) for k, n in enumerate(names)]
    x, u, extra = args[0], args[1], args[2:]
    out_next, out_sub = (ca.MX.sym("out_" + F.name_out(k), F.sparsity_out(k)) for k in range(2))
    nx, widths = x.shape[0], [a.shape[0] for a in args]
    nz = sum(widths)
    jac_f = f.jacobian()
    # the substeps' starts: x, then the interior ends (every second column with midpoints)
    ends = [out_sub[:, 2 * j + 1 if midpoints else j] for j in range(substeps - 1)]
    S = ca.horzcat(ca.MX.eye(nx), ca.MX(nx, nz - nx))
    interior = []
    for j, x_a in enumerate([x, *ends]):
        A, *rest = jac_f(x_a, u, *extra, f(x_a, u, *extra))[: len(args)]
        E = ca.horzcat(ca.MX(nx, nx), *rest)
        k1 = ca.mtimes(A, S) + E
        k2 = ca.mtimes(A, S + dt / 2 * k1) + E
        k3 = ca.mtimes(A, S + dt / 2 * k2) + E
        k4 = ca.mtimes(A, S + dt * k3) + E
        S_end = S + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if midpoints:
            interior.append((S + S_end) / 2 + dt / 8 * ca.mtimes(A, S - S_end))
        if j < substeps - 1:
            interior.append(S_end)
        S = S_end
    S_sub = ca.vertcat(*interior) if interior else ca.MX(0, nz)
    offsets = np.concatenate([[0], np.cumsum(widths)]).tolist()
    blocks = ca.horzsplit(S, offsets) + ca.horzsplit(S_sub, offsets)
    jac_names = [f"jac_{F.name_out(i)}_{n}" for i in range(2) for n in names]
    return ca.Function(
        "jac_F",
        [*args, out_next, out_sub],
        blocks,
        [*names, "out_" + F.name_out(0), "out_" + F.name_out(1)],
        jac_names,
    )


def linearisation(
    system: System, x: np.ndarray, u: np.ndarray, theta: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) = (df/dx, df/du) at (x, u), for the object parameters theta (default nominal)."""
    A, B = system.jacobians(x, u, system.theta_nominal if theta is None else theta)
    return np.array(A), np.array(B)


def minimal_coordinates(system: System, x_des: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
    """T (nx x 2m): state perturbations tangent to the grasp constraint, dx = T dz, z = (x_O, v_O).

    Under the rigid grasp q is a function of x_O, with dq = K dx_O and
    K = (dq/dt)/(dv_O) (dv_O/dx_O_dot) = (df_3/dv_O) J_Or at the goal.
    """
    m = system.m
    A, _ = linearisation(system, x_des, np.zeros(system.nu), theta)
    dq_dv = A[2 * m :, m : 2 * m]
    dxO_dv = A[:m, m : 2 * m]  # J_Or^-1
    K = dq_dv @ np.linalg.inv(dxO_dv)
    T = np.zeros((system.nx, 2 * m))
    T[:m, :m] = np.eye(m)
    T[m : 2 * m, m:] = np.eye(m)
    T[2 * m :, :m] = K
    return T


def riccati_terminal_weight(
    system: System,
    x_des: np.ndarray,
    u_des: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    h: float,
    theta: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """P from the discrete algebraic Riccati equation at the goal (Theorem 1's terminal cost).

    The redundant state x = [x_O, v_O, q] is not stabilisable as it stands (its
    grasp-inconsistent directions are uncontrollable), so the Riccati equation is
    solved in the minimal coordinates z = (x_O, v_O): the exact zero-order-hold
    discretisation of the linearisation at (x_des, u_des), with stage cost
    h (z^T T^T Q T z + u^T R u), the same as the OCP's. Returns P = L^T P_z L,
    where L picks z out of the error e, so that V(e) = e^T P e is the LQR
    cost-to-go of the OCP's own cost near the goal, and the LQR gain K (nu x nx):
    u_f = u_des - K e is the terminal controller of Theorem 1.
    """
    m = system.m
    A, B = linearisation(system, x_des, u_des, theta)
    T = minimal_coordinates(system, x_des, theta)
    Az, Bz = (A @ T)[: 2 * m], B[: 2 * m]
    nz, nu = Az.shape[0], Bz.shape[1]
    big = np.zeros((nz + nu, nz + nu))
    big[:nz, :nz], big[:nz, nz:] = Az, Bz
    E = scipy.linalg.expm(big * h)
    Ad, Bd = E[:nz, :nz], E[:nz, nz:]
    Pz = scipy.linalg.solve_discrete_are(Ad, Bd, h * T.T @ Q @ T, h * R)
    Kz = np.linalg.solve(h * R + Bd.T @ Pz @ Bd, Bd.T @ Pz @ Ad)
    L = np.zeros((2 * m, system.nx))
    L[:, : 2 * m] = np.eye(2 * m)
    return L.T @ Pz @ L, Kz @ L


@dataclass
class OcpLayout:
    """Where each stage's variables sit in w: ``[x_0, u_0, s_0, x_1, u_1, s_1, ..., x_N]``,
    with ``ns[k]`` slack variables s_k after u_k (none by default)."""

    nx: int
    nu: int
    N: int
    ns: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.ns = tuple(self.ns) or (0,) * self.N
        self._start = np.concatenate([[0], np.cumsum([self.nx + self.nu + n for n in self.ns])]).astype(int)

    def x_index(self, k: int) -> slice:
        """Slice of x_k in w."""
        start = int(self._start[k])
        return slice(start, start + self.nx)

    def u_index(self, k: int) -> slice:
        """Slice of u_k in w."""
        start = int(self._start[k]) + self.nx
        return slice(start, start + self.nu)

    def s_index(self, k: int) -> slice:
        """Slice of the slacks s_k in w."""
        start = int(self._start[k]) + self.nx + self.nu
        return slice(start, start + self.ns[k])

    @property
    def nw(self) -> int:
        """Number of decision variables."""
        return int(self._start[self.N]) + self.nx

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, nx), U (N, nu)) from w."""
        w = np.ravel(w)
        X = np.stack([w[self.x_index(k)] for k in range(self.N + 1)])
        U = np.stack([w[self.u_index(k)] for k in range(self.N)])
        return X, U

    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """w from (X, U) (slacks zero)."""
        w = np.zeros(self.nw)
        for k in range(self.N + 1):
            w[self.x_index(k)] = X[k]
        for k in range(self.N):
            w[self.u_index(k)] = U[k]
        return w


@dataclass(frozen=True)
class RowBlock:
    """Consecutive constraint rows of one stage: ``tag`` (``zero``: equalities, ``torque``,
    ``node``: plain state rows, ``midpoint``: the speed rows in the middle of a substep,
    ``barrier``, ``terminal``), the check point ``j`` of the interval
    they are evaluated at (:attr:`OcpConfig.checks`; ``j = checks``: the next node), and a name
    and kind per row."""

    tag: str
    j: int
    names: list[str]
    kinds: list[str]
    state_rows: tuple[int, ...] = ()  # the rows of the state constraint set (plain and barrier rows)


#: State-constraint kinds bounded from below only (one slack); the others are two-sided.
LOWER_BOUNDED_KINDS = (*COLLISION_KINDS, "singularity")


class SoftConstraints:
    """The slack variables of the softened OCP (exact l1 penalty on the state constraints).

    Every state-constraint row of the transcription (the plain rows, the barrier rows and
    the terminal set; not the gaps, the initial state or the torques: inputs stay hard)
    gets a slack ``s >= 0`` per side it can be violated on, relative to the row's size:
    ``g + E diag(scale) s`` must lie within the row's bounds, ``E`` holding +1 for a lower and
    -1 for an upper slack and ``scale_i`` the largest finite bound of the row (1 if none; the
    runtime parameter ``slack_scale``). The cost adds ``rho sum_i s_i`` (``slack_weight``): a
    violation of 1 % of a bound costs ``rho / 100`` whatever its units, and the penalty's
    gradient is the same for every row (which keeps the NLP well scaled). This is an exact
    penalty: when the hard problem is feasible and every multiplier (relative to its row's
    scale) is below rho, its solution is the soft problem's with s = 0 (Fletcher, Practical
    Methods of Optimization, 12.3).

    Slacks sit stage-wise after u_k (:attr:`layout`), so the softened QP keeps the OCP
    structure. ``hard_index`` / ``slack_index`` locate the hard w and the slacks in it.
    """

    def __init__(self, ocp: OptimalControlProblem) -> None:
        rows, signs, names, ns, state_rows = [], [], [], [], []
        row = 0
        for k in range(ocp.N):
            n_k = 0
            for block in ocp._stage_blocks(k):
                of_state = block.state_rows or (-1,) * len(block.names)  # -1: the terminal set
                for name, kind, i in zip(block.names, block.kinds, of_state, strict=True):
                    if block.tag in ("node", "midpoint", "barrier", "terminal"):
                        if block.tag == "terminal":
                            sides = [-1]
                        elif block.tag == "barrier" or kind in LOWER_BOUNDED_KINDS:
                            sides = [1]
                        else:
                            sides = [1, -1]
                        for sign in sides:
                            rows.append(row)
                            state_rows.append(i)
                            signs.append(sign)
                            names.append(f"{name} ({'lower' if sign > 0 else 'upper'} bound)")
                            n_k += 1
                    row += 1
            ns.append(n_k)
        self.rows, self.signs, self.names = np.array(rows, int), np.array(signs, float), names
        self.state_rows = np.array(state_rows, int)
        self.terminal_alpha = ocp.config.terminal_alpha
        self.n = len(rows)
        self.E = ca.DM(ca.Sparsity.triplet(row, self.n, rows, list(range(self.n))), signs)
        self.layout = OcpLayout(ocp.system.nx, ocp.system.nu, ocp.N, tuple(ns))
        hard, slack = [], []
        for k in range(ocp.N):
            start = self.layout.x_index(k).start
            hard += range(start, start + ocp.system.nx + ocp.system.nu)
            slack += range(self.layout.s_index(k).start, self.layout.s_index(k).stop)
        hard += range(self.layout.x_index(ocp.N).start, self.layout.nw)
        self.hard_index, self.slack_index = np.array(hard, int), np.array(slack, int)

    def scales(self, state_set: ConstraintSet) -> np.ndarray:
        """Per slack: the largest finite bound of its state-constraint row in magnitude (1 if none
        or zero; ``terminal_alpha`` for the terminal set), from the bounds in force (untightened:
        a margin or backoff does not change the weights)."""
        per_row = bound_scale(state_set.lower, state_set.upper)
        alpha = self.terminal_alpha if self.terminal_alpha else 1.0
        return np.where(self.state_rows >= 0, per_row[np.maximum(self.state_rows, 0)], alpha)

    def minimal(self, g: np.ndarray, lbg: np.ndarray, ubg: np.ndarray, scales: np.ndarray) -> np.ndarray:
        """The smallest (relative) slacks that make hard rows g admissible: the violations per
        side over the rows' ``scales``."""
        g = np.ravel(g)[self.rows]
        lower = np.maximum(lbg[self.rows] - g, 0.0)
        upper = np.maximum(g - ubg[self.rows], 0.0)
        return np.where(self.signs > 0, lower, upper) / scales

    def embed(self, w: np.ndarray, s: np.ndarray | None = None) -> np.ndarray:
        """The soft w of a hard w and slacks (default zero)."""
        out = np.zeros(self.layout.nw)
        out[self.hard_index] = w
        if s is not None:
            out[self.slack_index] = s
        return out


@dataclass(frozen=True)
class OcpConfig:
    """The structure of the OCP: what the generated code is built for (its cache key).

    ``terminal_weight``: ``riccati`` (P of the linearisation at the goal, recomputed
    when the goal, the weights or the load change), ``Q`` (P = Q), or ``given``
    (``Situation.P_diag``). ``barrier``: the collision rows as the discrete-time barrier
    ``h(x_{k+1}) >= (1 - gamma) h(x_k)`` (gamma a runtime parameter) instead of ``h >= 0``.
    ``parametric``: False compiles the situation in as constants (a new compile per value).
    ``soft``: the state constraints get slack variables with an exact l1 penalty
    (:class:`SoftConstraints`); False keeps them hard only. ``midpoints``: the speed bounds
    are checked in the middle of every RK4 substep as well (:func:`rk4_step`). A speed is
    one integral from the input: when a new input turns it, it can peak between two substep
    ends beyond its bound unseen (on a random paper-2 scene by 0.045 %). The positions,
    clearances and determinants, two integrals away, are smooth on that scale.
    """

    h: float
    intervals: int
    rk_substeps: int = 2
    input_set: Literal["box", "torque"] = "box"
    collision: CollisionMethod = "exact"
    barrier: bool = False
    terminal_weight: Literal["riccati", "Q", "given"] = "riccati"
    input_cost: Literal["offset", "absolute"] = "offset"
    terminal_alpha: float | None = None
    parametric: bool = True
    soft: bool = True
    midpoints: bool = False

    @property
    def checks(self) -> int:
        """The check points of the path constraints per interval (the last is the next node)."""
        return self.rk_substeps * (2 if self.midpoints else 1)


@dataclass(frozen=True)
class Situation:
    """The numbers of one situation, all changeable at run time without a rebuild.

    ``Q_diag``/``R_diag`` the cost weights, ``P_diag`` the terminal weight when it is
    given, ``theta`` the object's inertial parameters (:data:`coopmpc.object.OBJECT_PARAMETERS`),
    ``gamma`` the barrier's decay, obstacles by centre (Z, 3), velocity (Z, 3) and shape
    matrix P (Z, 3, 3) at the current time, and the bounds (:class:`~coopmpc.constraints.Limits`).
    ``slack_weight``: rho of the exact penalty on the softened state constraints, per unit of
    violation relative to the row's bound (:class:`SoftConstraints`). ``state_margin``: a further
    tightening of each state-constraint row (absolute, in the row's units; at most
    :data:`~coopmpc.constraints.MAX_STATE_MARGIN` of the row's room is used,
    :func:`~coopmpc.constraints.margin_cap`), for instance
    the model's observed prediction error (:class:`~coopmpc.controller.PredictionErrorMargin`).
    """

    x_des: np.ndarray
    Q_diag: np.ndarray
    R_diag: np.ndarray
    theta: np.ndarray
    limits: Limits
    gamma: float = 0.0
    obstacle_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    obstacle_velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    obstacle_shape: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    P_diag: np.ndarray | None = None
    slack_weight: float = 1e5
    state_margin: np.ndarray | None = None


#: The entries of a situation that ``parametric: false`` compiles in (the bounds stay numbers).
_COMPILED_IN = (
    "x_des",
    "Q_diag",
    "R_diag",
    "theta",
    "gamma",
    "obstacle_center",
    "obstacle_velocity",
    "obstacle_shape",
    "P_diag",
    "slack_weight",
)


def _same(a: object, b: object) -> bool:
    """Whether two situation entries are equal (arrays by value, None only with None)."""
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a, b))


def _only_margin_changed(previous: Situation, situation: Situation) -> bool:
    """Whether a new situation differs from the last in its ``state_margin`` at most (every
    other entry the same object, as :func:`dataclasses.replace` keeps them)."""
    return all(
        getattr(previous, f.name) is getattr(situation, f.name)
        for f in fields(Situation)
        if f.name != "state_margin"
    )


class ParameterLayout:
    """Where each runtime parameter sits in p (see the module docstring)."""

    def __init__(self, nx: int, nu: int, N: int, n_obstacles: int, n_slacks: int = 0) -> None:
        sizes = {
            "x0": nx,
            "x_ref": (N + 1) * nx,  # the state the cost tracks at each node (the goal when regulating)
            "u_ref": N * nu,  # the input it tracks on each interval
            "Q": nx,
            "R": nu,
            "P": nx * nx,
            "theta": len(OBJECT_PARAMETERS),
            "gamma": 1,
            "obstacles": (OBSTACLE_ENV + 3) * n_obstacles,  # centre, velocity, inverse shape
            "slack_scale": n_slacks,  # the size of each slack's row
            "slack_weight": 1,  # rho
        }
        self.slices: dict[str, slice] = {}
        start = 0
        for name, n in sizes.items():
            self.slices[name] = slice(start, start + n)
            start += n
        self.size = start
        self.n_obstacles = n_obstacles

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]

    def obstacle_env(self, p: ca.SX | ca.MX, tau: float) -> ca.SX | ca.MX:
        """The obstacles' env (:func:`coopmpc.constraints.obstacle_env` layout) predicted tau s ahead."""
        blocks = []
        obs = p[self["obstacles"]]
        for z in range(self.n_obstacles):
            b = obs[(OBSTACLE_ENV + 3) * z : (OBSTACLE_ENV + 3) * (z + 1)]
            blocks += [b[:3] + tau * b[3:6], b[6:]]
        return ca.vertcat(*blocks) if blocks else p[0:0]


class OptimalControlProblem:
    """The NLP of one NMPC step, built once: ``min_w J(w; p)  s.t.  lbg <= g(w; p) <= ubg``.

    Built from a :class:`~coopmpc.system.System`, an :class:`OcpConfig` (the structure)
    and a :class:`Situation` (the numbers, see :meth:`set_situation`); ``state_set`` may
    pass the state constraints already built for that system and situation. Attributes: ``nlp``
    (dict for ``nlpsol``, SX), ``lbw, ubw, lbg, ubg`` (the current bounds), ``layout``,
    ``params`` (:class:`ParameterLayout`), ``F`` (the RK4 step ``(x, u, theta)``),
    ``equality`` (per constraint), ``ng_stage`` (stage-wise constraint counts, see
    :meth:`transcribe`), ``P``, ``K``, ``u_hold``, ``u_ref``, ``x_des``, ``version`` (counts
    the changes of the situation; back-ends refresh what depends on it).
    """

    def __init__(
        self,
        system: System,
        config: OcpConfig,
        situation: Situation,
        obstacle_names: list[str],
        state_set: ConstraintSet | None = None,
    ) -> None:
        self.system, self.config = system, config
        self.obstacle_names = list(obstacle_names)
        self.h, self.N = config.h, config.intervals
        nx, nu, N = system.nx, system.nu, self.N
        self.layout = OcpLayout(nx, nu, N)
        self.F = rk4_step(system.f_param, self.h, config.rk_substeps, midpoints=config.midpoints)
        env0 = obstacle_env(situation.obstacle_center, situation.obstacle_shape)
        self.state_set: ConstraintSet = state_set or state_constraints(
            system, self.obstacle_names, situation.limits, config.collision, env0
        )
        _, _, self.torque_set = input_constraints(system, situation.limits, config.input_set)
        self._barrier = np.array(
            [config.barrier and k in COLLISION_KINDS for k in self.state_set.kinds], bool
        )
        # the state rows held plainly and the collision rows held as the barrier
        self._plain_rows = np.nonzero(~self._barrier)[0].tolist()
        self._barrier_rows = np.nonzero(self._barrier)[0].tolist()
        self._blocks: dict[int, list[RowBlock]] = {}  # _stage_blocks, per stage (the structure)
        # the rows checked in the middle of every RK4 substep (config.midpoints): the speed bounds
        self._midpoint_rows = tuple(
            i for i, kind in enumerate(self.state_set.kinds) if config.midpoints and kind == "velocity"
        )
        self.midpoint_constraints = (
            self.state_set.rows_function(self._midpoint_rows, "midpoint") if config.midpoints else None
        )
        # the barrier's h(x_k) at each node: the collision rows alone (their Jacobian is a
        # quarter of the whole set's on tiago-3-table)
        self.barrier_constraints = (
            self.state_set.rows_function(tuple(self._barrier_rows), "barrier") if self._barrier_rows else None
        )
        # the state rows of interval_constraints, check point after check point
        every = np.arange(len(self.state_set.kinds))
        self._interval_rows = np.concatenate(
            [
                np.array(self._midpoint_rows, int) if self._is_midpoint(j) else every
                for j in range(1, config.checks + 1)
            ]
        )
        self._sources: dict[str, np.ndarray] | None = None  # _bound_sources (the structure)
        self._unmargined: tuple | None = None  # _unmargined_bounds, for the situation in force
        self._tightened: dict[float, tuple] = {}  # _state_bounds: per backoff, for the bounds in force
        self.soft = SoftConstraints(self) if config.soft else None
        self.params = ParameterLayout(nx, nu, N, len(obstacle_names), self.soft.n if self.soft else 0)
        self.reference: tuple[np.ndarray, np.ndarray] | None = None  # see set_reference
        self.version = 0  # counts the changes of the situation (the margin's too)
        self.parameter_version = 0  # counts the changes of p after x0 (the situation's or the reference's)
        self.cost_version = 0  # counts the changes of the cost's weights Q, R, P only
        self.set_situation(situation)
        self.nlp, _, _, self.equality, self.ng_stage = self.transcribe(ca.SX)
        self.objective = ca.Function("J", [self.nlp["x"], self.nlp["p"]], [self.nlp["f"]])
        H = ca.hessian(self.nlp["f"], self.nlp["x"])[0]  # constant in w: the cost is quadratic
        self.cost_hessian = ca.Function("H", [self.nlp["p"]], [H])

    # ------------------------------------------------------------------ the situation
    def set_situation(self, situation: Situation) -> None:
        """Take a new situation: goal, weights, load, obstacles and bounds (no rebuild)."""
        system, cfg = self.system, self.config
        previous = getattr(self, "situation", None)
        if previous is not None and _only_margin_changed(previous, situation):
            # the error margin of every sample: the state rows' bounds move, nothing else
            self.situation = situation
            self.version += 1
            self.lbg, self.ubg = self._bounds()
            return
        changed = [
            k
            for k in _COMPILED_IN
            if previous is not None and not _same(getattr(previous, k), getattr(situation, k))
        ]
        if self.version and not cfg.parametric and changed:
            raise ValueError(
                f"this OCP has its situation compiled in (parametric: false): {', '.join(changed)} cannot "
                "change; build it anew (its bounds and state_margin can change)"
            )
        Z = len(self.obstacle_names)
        for key, shape in (
            ("x_des", (system.nx,)),
            ("Q_diag", (system.nx,)),
            ("R_diag", (system.nu,)),
            ("theta", (len(OBJECT_PARAMETERS),)),
            ("obstacle_center", (Z, 3)),
            ("obstacle_velocity", (Z, 3)),
            ("obstacle_shape", (Z, 3, 3)),
        ):
            if np.shape(getattr(situation, key)) != shape:
                raise ValueError(
                    f"situation.{key} has shape {np.shape(getattr(situation, key))}; it needs {shape}"
                )
        self.situation = situation
        if previous is not None and all(
            _same(getattr(previous, k), getattr(situation, k))
            for k in ("x_des", "Q_diag", "R_diag", "theta", "P_diag")
        ):  # only obstacles, gamma or bounds changed: the goal's wrench, P and the cost stay
            self.version += 1
            self._update_bounds()
            return
        weights = (self.Q, self.R, self.P) if previous is not None else None
        self.x_des = np.asarray(situation.x_des, float)
        self.Q, self.R = np.diag(situation.Q_diag), np.diag(situation.R_diag)
        self.u_hold = system.holding_wrench(self.x_des, situation.theta)
        self.u_ref = self.u_hold if cfg.input_cost == "offset" else np.zeros(system.nu)
        if cfg.terminal_weight != "riccati":
            self.K: np.ndarray | None = None  # LQR gain of the terminal controller (P: riccati)
        if cfg.terminal_weight == "riccati":
            if cfg.input_cost != "offset":
                raise ValueError(
                    "controller.weights.P: 'riccati' needs input_cost 'offset' (the goal is an equilibrium "
                    "of the cost only then); give P as 'Q', a number or a list instead"
                )
            if not self._riccati_current(previous, situation):
                self.P, self.K = riccati_terminal_weight(
                    system, self.x_des, self.u_hold, self.Q, self.R, self.h, situation.theta
                )
                self._riccati_theta = np.array(situation.theta, float)
        elif cfg.terminal_weight == "Q":
            self.P = self.Q.copy()
        else:
            self.P = np.diag(situation.P_diag)
        self.version += 1
        if weights is None or not all(
            np.array_equal(old, new) for old, new in zip(weights, (self.Q, self.R, self.P), strict=True)
        ):  # the cost's Hessian: a new goal or load alone leaves it (they enter p)
            self.cost_version += 1
        self._update_bounds()

    def _riccati_current(self, previous: Situation | None, situation: Situation) -> bool:
        """Whether the Riccati terminal weight in force still serves: only the load changed, by
        less than 1 % of its size since P was computed. An estimated load changes at every
        sample; the goal's holding wrench follows it exactly, while P (its discrete Riccati
        equation costs 16 ms on paper-1, ten times the rest of a sample) follows it in steps."""
        same = ("x_des", "Q_diag", "R_diag", "P_diag")
        if previous is None or not all(_same(getattr(previous, k), getattr(situation, k)) for k in same):
            return False
        ref = self._riccati_theta
        change = np.linalg.norm(np.asarray(situation.theta, float) - ref)
        return bool(change <= 1e-2 * max(np.linalg.norm(ref), 1e-12))

    def set_goal(self, pose: np.ndarray, q_des: np.ndarray | None = None) -> None:
        """A new goal pose of the object; q_des by inverse kinematics from the current one."""
        system = self.system
        pose = np.asarray(pose, float)
        if pose.shape != (system.m,):
            raise ValueError(
                f"goal pose has {pose.size} entries; the task {list(system.task)} has {system.m}"
            )
        if q_des is None:
            q_des, residual = system.inverse_kinematics(pose, self.x_des[2 * system.m :])
            if residual > 1e-9:
                raise ValueError(
                    f"goal pose {pose.tolist()} cannot be held by the grasps (inverse kinematics residual "
                    f"{residual:.2g}); give q_des, or a goal within the arms' reach"
                )
        x_des = system.state(pose, np.zeros(system.m), q_des)
        self.set_situation(replace(self.situation, x_des=x_des))

    def set_obstacles(
        self,
        centers: np.ndarray | None = None,
        velocities: np.ndarray | None = None,
        shapes: np.ndarray | None = None,
    ) -> None:
        """Obstacles' centres (Z, 3), velocities (Z, 3) and shape matrices P (Z, 3, 3), now."""
        s = self.situation
        self.set_situation(
            replace(
                s,
                obstacle_center=s.obstacle_center
                if centers is None
                else np.asarray(centers, float).reshape(-1, 3),
                obstacle_velocity=s.obstacle_velocity
                if velocities is None
                else np.asarray(velocities, float).reshape(-1, 3),
                obstacle_shape=s.obstacle_shape
                if shapes is None
                else np.asarray(shapes, float).reshape(-1, 3, 3),
            )
        )

    def set_parameters(self, **values: object) -> None:
        """Change entries of the situation by name (``Q_diag``, ``R_diag``, ``theta``, ``gamma``,
        ``P_diag``, ``slack_weight``, ``state_margin``) or of its limits (``u_max``, ``qdot_max``,
        ``q_lower``, ``q_upper``, ``det_min``, ``theta_max``, ``backoff``)."""
        s = self.situation
        limit_keys = {k: values.pop(k) for k in list(values) if k in Limits.__dataclass_fields__}
        unknown = [k for k in values if k not in Situation.__dataclass_fields__ or k in ("limits",)]
        if unknown:
            raise ValueError(
                f"unknown parameters {unknown}; choose from {sorted(Situation.__dataclass_fields__)} "
                f"or the limits {sorted(Limits.__dataclass_fields__)}"
            )
        scalars = ("gamma", "slack_weight")
        values = {
            k: (v if v is None else float(v) if k in scalars else np.asarray(v, float))
            for k, v in values.items()
        }
        self.set_situation(replace(s, limits=s.limits.changed(**limit_keys), **values))

    def set_state_margin(self, margin: np.ndarray | None) -> None:
        """The situation's ``state_margin`` alone (what :meth:`set_parameters` sets by that
        name), by the short way a margin changed at every sample takes: the state rows'
        bounds move, nothing else."""
        self.set_situation(
            replace(self.situation, state_margin=None if margin is None else np.asarray(margin, float))
        )

    def set_reference(self, X: np.ndarray | None, U: np.ndarray | None = None) -> None:
        """Track a reference over the horizon: the states X (N+1, nx) at the nodes and the inputs
        U (N, nu) on the intervals (default: the goal's holding wrench); None regulates to the
        goal again (the paper's cost). The terminal cost (and the terminal set) centre on X[N].
        Numbers only: no rebuild, no change of the cost's Hessian; called at every sample by a
        :class:`~coopmpc.guide.Guide`."""
        if X is None:
            self.reference = None
        else:
            nx, nu, N = self.system.nx, self.system.nu, self.N
            X = np.asarray(X, float)
            U = np.tile(self.u_ref, (N, 1)) if U is None else np.asarray(U, float)
            if X.shape != (N + 1, nx) or U.shape != (N, nu):
                raise ValueError(
                    f"a reference needs X of shape {(N + 1, nx)} and U of shape {(N, nu)}; got "
                    f"{X.shape} and {U.shape}"
                )
            if not self.config.parametric:
                raise ValueError(
                    "this OCP has its situation compiled in (parametric: false): a reference cannot be "
                    "tracked; set controller.parametric: true"
                )
            if self.config.input_cost == "absolute":  # the paper as printed penalises u itself
                U = np.zeros_like(U)
            self.reference = (X, U)
        self.p_situation = self._all_situation_parameters()
        self.parameter_version += 1

    def parameters(self, x0: np.ndarray) -> np.ndarray:
        """p for a measured state, in the current situation (everything but x0 kept from the last
        change of the situation: the solvers call this at every sample)."""
        return np.concatenate([np.asarray(x0, float), self.p_situation])

    def _all_situation_parameters(self) -> np.ndarray:
        """p after x0: the situation's entries, the slacks' scales and rho."""
        return np.concatenate([self._situation_parameters(), self.slack_scale, [self.situation.slack_weight]])

    def _situation_parameters(self) -> np.ndarray:
        """The entries of p after x0 (:class:`ParameterLayout`), from the current situation."""
        s = self.situation
        obstacles = [
            np.r_[c, v, np.linalg.inv(P).ravel()]
            for c, v, P in zip(s.obstacle_center, s.obstacle_velocity, s.obstacle_shape, strict=True)
        ]
        if self.reference is None:  # regulation to the goal: every node's reference is x_des
            x_ref, u_ref = np.tile(self.x_des, self.N + 1), np.tile(self.u_ref, self.N)
        else:
            x_ref, u_ref = (r.ravel() for r in self.reference)
        return np.concatenate(
            [
                x_ref,
                u_ref,
                np.asarray(s.Q_diag, float),
                np.asarray(s.R_diag, float),
                self.P.ravel(),
                np.asarray(s.theta, float),
                [s.gamma],
                *obstacles,
            ]
        )

    # ------------------------------------------------------------------ the NLP
    def _stage_blocks(self, k: int) -> list[RowBlock]:
        """The constraint rows of stage k in their order (the structure, no expressions).

        Stage k < N: the gap, ``x_0 - x(t_i)`` (k = 0), the torques, then at every RK4 substep
        end (j = checks is the node x_{k+1}, predicted as F(x_k, u_k)) the plain state rows and
        the barrier rows, and with ``midpoints`` the speed rows at every substep's middle
        (check points j = 1..checks in time order); the last stage ends with the
        terminal set. Every row depends on (x_k, u_k) only; stage N has none.
        """
        if k in self._blocks:
            return self._blocks[k]
        if k == self.N:
            return []
        nx, cs, cfg = self.system.nx, self.state_set, self.config
        checks = cfg.checks
        plain, barrier = self._plain_rows, self._barrier_rows
        blocks = [RowBlock("zero", 0, [f"gap {k}"] * nx, ["gap"] * nx)]
        if k == 0:
            blocks.append(RowBlock("zero", 0, ["initial state"] * nx, ["initial"] * nx))
        if self.torque_set is not None:
            names = self.torque_set.names
            blocks.append(
                RowBlock(
                    "torque", 0, [f"{n} at t+{k * self.h:.3g} s" for n in names], ["torque"] * len(names)
                )
            )
        per_end = (("node", plain, ""), ("barrier", barrier, " (barrier)"))
        per_middle = (("midpoint", list(self._midpoint_rows), ""),)
        for j in range(1, checks + 1):
            at = f"at t+{(k + j / checks) * self.h:.3g} s"
            for tag, rows, label in per_middle if self._is_midpoint(j) else per_end:
                if rows:
                    names = [f"{cs.names[i]}{label} {at}" for i in rows]
                    blocks.append(RowBlock(tag, j, names, [cs.kinds[i] for i in rows], tuple(rows)))
        if k == self.N - 1 and cfg.terminal_alpha is not None:
            blocks.append(RowBlock("terminal", 0, ["terminal set"], ["terminal"]))
        self._blocks[k] = blocks
        return blocks

    def transcribe(
        self,
        sym: type = ca.SX,
        layout: OcpLayout | None = None,
        sensitivities: Sensitivities = "exact",
        first: bool = False,
    ) -> tuple[dict, np.ndarray, np.ndarray, list[bool], list[int]]:
        """The NLP with hard state constraints, with ``sym`` (SX: every function inlined; MX:
        calls to F and the constraints), its decision variables laid out by ``layout`` (default
        :attr:`layout`; the soft layout leaves room for the slacks), the RK4 step's derivatives
        formed as ``sensitivities`` says (MX only; :func:`rk4_step`).

        Constraint order is stage-wise, ``[gap_0, c_0, gap_1, c_1, ..., gap_{N-1}, c_{N-1}]``
        with ``gap_k = x_{k+1} - F(x_k, u_k)`` and ``c_k`` the rows of :meth:`_stage_blocks`,
        functions of ``(x_k, u_k)`` only: the path constraints of the interval's substeps and
        of the next node as predicted, and the barrier rows ``h(x_sub_j) - (1 - gamma_j) h(x_k)``
        (``gamma_j = 1 - (1 - gamma)^(j / checks)``). Returns
        ``(nlp, lbg, ubg, equality, ng_stage)`` with ``ng_stage[k] = len(c_k)`` (0 for k = N)
        and the current bounds. With ``first`` the nlp has a further entry ``"first"``: the rows
        of :meth:`interval_constraints` over the first interval from (x_0, u_0), formed from the
        same evaluations as stage 0's rows (what a real-time step checks, at no further cost;
        not for an NLP solver, which takes x, p, f and g only).
        """
        nx, N, cfg = self.system.nx, self.N, self.config
        if sym is ca.SX:
            F = self.F
        else:
            F = rk4_step(self.system.f_param, self.h, cfg.rk_substeps, sym, cfg.midpoints, sensitivities)
        layout = layout or self.layout
        W = sym.sym("w", layout.nw)
        p_in = sym.sym("p", self.params.size)
        p = p_in if cfg.parametric else ca.vertcat(p_in[:nx], ca.DM(self.parameters(self.x_des)[nx:]))
        P_ = self.params
        x0 = p[P_["x0"]]
        x_ref = ca.reshape(p[P_["x_ref"]], nx, N + 1)
        u_ref = ca.reshape(p[P_["u_ref"]], self.system.nu, N)
        q_w, r_w, Pm = p[P_["Q"]], p[P_["R"]], ca.reshape(p[P_["P"]], nx, nx)
        theta, gamma = p[P_["theta"]], p[P_["gamma"]]
        Xs = [W[layout.x_index(k)] for k in range(N + 1)]
        Us = [W[layout.u_index(k)] for k in range(N)]
        plain, barrier = self._plain_rows, self._barrier_rows
        g_fn = self.state_set.function
        checks = cfg.checks
        rows, ng_stage, J = [], [], 0
        first_interval = None
        for k in range(N):
            x_next, x_sub = F(Xs[k], Us[k], theta)
            states = [x_sub[:, j] for j in range(checks - 1)] + [x_next]
            h_now = self.barrier_constraints(Xs[k], P_.obstacle_env(p, k * self.h)) if barrier else None
            # the state rows at each check point j, evaluated once (the node and the barrier rows
            # take their entries from the same evaluation)
            at_check = [
                (self.midpoint_constraints if self._is_midpoint(j) else g_fn)(
                    states[j - 1], P_.obstacle_env(p, (k + j / checks) * self.h)
                )
                for j in range(1, checks + 1)
            ]
            if k == 0 and first:  # interval_constraints' rows, from these evaluations
                torque = [self.torque_set.function(Xs[0], Us[0])] if self.torque_set is not None else []
                first_interval = ca.vertcat(*at_check, *torque)
            stage = []
            for block in self._stage_blocks(k):
                if block.tag == "zero":
                    expr = Xs[k + 1] - x_next if block.kinds[0] == "gap" else Xs[0] - x0
                elif block.tag == "torque":
                    expr = self.torque_set.function(Xs[k], Us[k])
                elif block.tag == "terminal":
                    eN = x_next - x_ref[:, N]
                    expr = eN.T @ Pm @ eN
                else:
                    g_j = at_check[block.j - 1]
                    if block.tag == "midpoint":  # the speed rows alone
                        expr = g_j
                    elif block.tag == "node":
                        expr = g_j[plain]
                    else:  # the barrier over the fraction j / checks of the interval
                        gamma_j = 1 - (1 - gamma) ** (block.j / checks)
                        expr = g_j[barrier] - (1 - gamma_j) * h_now
                stage.append(expr)
            rows += stage
            ng_stage.append(sum(e.shape[0] for e in stage[1:]))
            e, du = Xs[k] - x_ref[:, k], Us[k] - u_ref[:, k]
            J += self.h * (ca.dot(q_w, e * e) + ca.dot(r_w, du * du))
        ng_stage.append(0)
        eN = Xs[N] - x_ref[:, N]
        J += eN.T @ Pm @ eN
        g = ca.vertcat(*rows)
        eq = [b.tag == "zero" for k in range(N) for b in self._stage_blocks(k) for _ in b.names]
        lbg, ubg = self._bounds()
        nlp = {"x": W, "p": p_in, "f": J, "g": g}
        if first:
            nlp["first"] = first_interval
        return nlp, lbg, ubg, eq, ng_stage

    def soft_nlp(self, sym: type = ca.MX) -> dict:
        """The softened NLP, stage-wise in ``soft.layout``: the transcription of :meth:`transcribe`
        on that layout, ``min J + rho sum_i s_i`` subject to ``g + E diag(scale) s`` within the
        same bounds, ``s >= 0`` (:class:`SoftConstraints`; rho is the parameter
        ``slack_weight``, the scales ``slack_scale``)."""
        soft = self.soft
        nlp = self.transcribe(sym, soft.layout)[0]
        W, p = nlp["x"], nlp["p"]
        s = W[soft.slack_index.tolist()]
        f = nlp["f"] + p[self.params["slack_weight"]] * ca.sum1(s)
        return {"x": W, "p": p, "f": f, "g": nlp["g"] + ca.mtimes(soft.E, p[self.params["slack_scale"]] * s)}

    def _state_bounds(self, backoff: float, margin: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The state constraints' bounds in the current limits, tightened by ``backoff`` (relative)
        and, with ``margin``, by the situation's ``state_margin`` (absolute, capped by
        :func:`~coopmpc.constraints.margin_cap`)."""
        _, lo, hi, cap = self._tightening(backoff)
        if margin and self.situation.state_margin is not None:
            m = np.minimum(np.maximum(self.situation.state_margin, 0.0), cap)
            return lo + m, hi - m
        return lo.copy(), hi.copy()

    def _tightening(self, backoff: float) -> tuple:
        """(the state set in force, its bounds tightened by ``backoff``, the margin's cap), made
        once per bounds in force (they change rarely)."""
        cs = self.current_state_set
        held = self._tightened.get(backoff)
        if held is None or held[0] is not cs:
            held = (cs, *cs.tightened(backoff), margin_cap(cs.lower, cs.upper))
            self._tightened[backoff] = held
        return held

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lbg, ubg) of the transcription's rows for the current situation: its bounds without
        the state margin (:meth:`_unmargined_bounds`, made again only when something else
        changes) with the margin's share moved onto the state rows (it changes at every sample)."""
        if self._unmargined is None:
            self._unmargined = self._unmargined_bounds()
        lo, hi, share = self._unmargined
        lbg, ubg = lo.copy(), hi.copy()
        if self.situation.state_margin is not None:
            src = self._bound_sources()
            s_lo, s_hi = self._state_bounds(self.situation.limits.backoff)
            rows, index = src["state_rows"], src["state_index"]
            lbg[rows], ubg[rows] = s_lo[index] * share, s_hi[index]
        return lbg, ubg

    def _unmargined_bounds(self) -> tuple[np.ndarray, ...]:
        """(lbg, ubg) without the state margin (vectorised over :meth:`_bound_sources`), and the
        share of each state row's lower bound it keeps (1, or a barrier row's gamma_j)."""
        s = self.situation
        src = self._bound_sources()
        s_lo, s_hi = self._state_bounds(s.limits.backoff, margin=False)
        lo, hi = src["lower"].copy(), src["upper"].copy()
        rows, index = src["state_rows"], src["state_index"]
        lo[rows], hi[rows] = s_lo[index], s_hi[index]
        # the barrier rows over the fraction j / checks of the interval: gamma_j h(x_k) below
        share = np.ones(len(lo))
        share[src["barrier_rows"]] = 1 - (1 - s.gamma) ** src["barrier_share"]
        lo[src["barrier_rows"]] *= share[src["barrier_rows"]]
        state_share = share[rows]
        rows = src["torque_rows"]
        lo[rows], hi[rows] = self.torque_lower[src["torque_index"]], self.torque_upper[src["torque_index"]]
        return lo, hi, state_share

    def _bound_sources(self) -> dict[str, np.ndarray]:
        """Where each transcription row takes its bounds from (the structure, built once): the
        state rows' entries of the state set (``state_rows``, ``state_index``), the barrier
        rows' fractions j / checks of the interval, the torque rows' entries, and the fixed bounds of
        the others (the gaps and the initial state at zero, the terminal set below alpha)."""
        if self._sources is not None:
            return self._sources
        checks = self.config.checks
        state_rows, state_index, barrier_rows, barrier_share, torque_rows, torque_index = (
            [] for _ in range(6)
        )
        lower, upper, start = [], [], 0
        for k in range(self.N):
            for block in self._stage_blocks(k):
                size = len(block.names)
                rows = list(range(start, start + size))
                lo, hi = np.zeros(size), np.zeros(size)
                if block.tag in ("node", "midpoint", "barrier"):
                    state_rows += rows
                    state_index += block.state_rows
                    if block.tag == "barrier":
                        barrier_rows += rows
                        barrier_share += [block.j / checks] * size
                elif block.tag == "torque":
                    torque_rows += rows
                    torque_index += range(size)
                elif block.tag == "terminal":
                    lo, hi = np.array([-np.inf]), np.array([self.config.terminal_alpha])
                lower.append(lo)
                upper.append(hi)
                start += size
        as_int = {"dtype": int}
        self._sources = {
            "lower": np.concatenate(lower),
            "upper": np.concatenate(upper),
            "state_rows": np.array(state_rows, **as_int),
            "state_index": np.array(state_index, **as_int),
            "barrier_rows": np.array(barrier_rows, **as_int),
            "barrier_share": np.array(barrier_share, float),
            "torque_rows": np.array(torque_rows, **as_int),
            "torque_index": np.array(torque_index, **as_int),
        }
        return self._sources

    def _update_bounds(self) -> None:
        """The numbers that follow the situation: every bound, and the parameters but x0."""
        limits = self.situation.limits
        if limits is not getattr(self, "_limits", None):  # a margin or an obstacle leaves them be
            self._limits = limits
            # the state constraints with the bounds in force (untightened: what a result is audited by)
            self.current_state_set = self.state_set.with_limits(self.system, limits)
            self.u_lower, self.u_upper, self.torque_lower, self.torque_upper = input_bounds(
                limits, self.config.input_set
            )
            self.slack_scale = np.zeros(0) if self.soft is None else self.soft.scales(self.current_state_set)
        self._unmargined = None  # the situation changed beyond its margin
        self.lbg, self.ubg = self._bounds()
        p_situation = self._all_situation_parameters()
        if not np.array_equal(p_situation, getattr(self, "p_situation", None)):
            self.p_situation = p_situation
            self.parameter_version += 1
        u_lo, u_hi = self.u_lower, self.u_upper
        lbw, ubw = np.full(self.layout.nw, -np.inf), np.full(self.layout.nw, np.inf)
        for k in range(self.N):
            lbw[self.layout.u_index(k)], ubw[self.layout.u_index(k)] = u_lo, u_hi
        self.lbw, self.ubw = lbw, ubw

    def _is_midpoint(self, j: int) -> bool:
        """Whether check point j (1..checks) of an interval is a substep's middle."""
        return self.config.midpoints and j % 2 == 1

    def interval_constraints(self) -> ca.Function:
        """c(x, u, p): the path constraints over one interval run from (x, u).

        The state constraints at the interior substep ends and at F(x, u) (the obstacles
        where they will be then), the speed rows in the substeps' middles with
        ``midpoints``, and the torques: what the plant meets over the next
        sampling period if the prediction model is exact. A solver whose plan is only
        approximately admissible (``rti``) checks its first input with it, against
        :meth:`interval_bounds`.
        """
        x, u = ca.SX.sym("x", self.system.nx), ca.SX.sym("u", self.system.nu)
        p = ca.SX.sym("p", self.params.size)
        theta = p[self.params["theta"]]
        x_next, x_sub = self.F(x, u, theta)
        states = [x_sub[:, j] for j in range(x_sub.shape[1])] + [x_next]
        rows = []
        for j, state in enumerate(states, start=1):
            env = self.params.obstacle_env(p, j / len(states) * self.h)
            g = self.midpoint_constraints if self._is_midpoint(j) else self.state_set.function
            rows.append(g(state, env))
        if self.torque_set is not None:
            rows.append(self.torque_set.function(x, u))
        return ca.Function("interval_constraints", [x, u, p], [ca.vertcat(*rows)], ["x", "u", "p"], ["c"])

    def interval_bounds(self, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of :meth:`interval_constraints`: the state bounds tightened by ``margin``
        (as ``backoff``, plainly: collisions as h >= 0, no barrier), and the torques'."""
        lo, hi = self._state_bounds(margin)
        rows = self._interval_rows
        if self.torque_set is None:
            return lo[rows], hi[rows]
        return np.concatenate([lo[rows], self.torque_lower]), np.concatenate([hi[rows], self.torque_upper])

    def terminal_input(self, x: np.ndarray) -> np.ndarray:
        """u_f: the LQR terminal controller u_des - K e (the holding wrench without a Riccati P), in U."""
        u = self.u_hold.copy() if self.K is None else self.u_hold - self.K @ (x - self.x_des)
        lo, hi = self.lbw[self.layout.u_index(0)], self.ubw[self.layout.u_index(0)]
        return np.clip(u, lo, hi)

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """A cold start: hold the measured state with the holding wrench."""
        X = np.tile(x0, (self.N + 1, 1))
        U = np.tile(
            np.clip(self.u_hold, self.lbw[self.layout.u_index(0)], self.ubw[self.layout.u_index(0)]),
            (self.N, 1),
        )
        return self.layout.pack(X, U)

    def shifted_guess(
        self,
        w: np.ndarray,
        x0: np.ndarray | None,
        step: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    ) -> np.ndarray:
        """Warm start: the previous plan shifted by one interval, the last input repeated; its
        first state x0 (None: the plan's own prediction of it). ``step(x, u)``: the model's
        sample that extends it, with the situation's load (default :attr:`F` in CasADi's
        virtual machine; a controller passes its brake's compiled one)."""
        X, U = self.layout.unpack(w)
        U = np.vstack([U[1:], U[-1:]])
        if step is None:
            x_end = np.array(self.F(X[-1], U[-1], self.situation.theta)[0]).ravel()
        else:
            x_end = step(X[-1], U[-1])
        X = np.vstack([X[1:], x_end])
        if x0 is not None:
            X[0] = x0
        return self.layout.pack(X, U)
