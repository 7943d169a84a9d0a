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
also checked at the interior RK4 substep states, and tightened by ``backoff``.

Terminal cost ``V = e^T P e`` with P either the discrete Riccati matrix of the system
linearised at the goal (``P: riccati``, see :func:`riccati_terminal_weight`), or as
given; an optional terminal set ``e^T P e <= terminal_alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from coopmpc.constraints import COLLISION_KINDS, ConstraintSet, input_constraints, state_constraints
from coopmpc.scenario import Scenario
from coopmpc.system import System


def rk4_step(f: ca.Function, h: float, substeps: int, sym: type = ca.SX) -> ca.Function:
    """F(x, u) -> (x_next, x_sub): the state after h under constant u by ``substeps`` RK4 steps.

    ``x_sub`` (nx x substeps-1) holds the states at the interior substep ends, where
    the OCP checks the path constraints between the shooting nodes as well. With
    ``sym=ca.MX`` f stays a function call, so derivatives of F are chained through
    the derivatives of f instead of being expanded (much smaller generated code).
    """
    x = sym.sym("x", f.size1_in(0))
    u = sym.sym("u", f.size1_in(1))
    dt = h / substeps
    xk = x
    interior = []
    for j in range(substeps):
        k1 = f(xk, u)
        k2 = f(xk + dt / 2 * k1, u)
        k3 = f(xk + dt / 2 * k2, u)
        k4 = f(xk + dt * k3, u)
        xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if j < substeps - 1:
            interior.append(xk)
    x_sub = ca.horzcat(*interior) if interior else sym.zeros(x.shape[0], 0)
    return ca.Function("F", [x, u], [xk, x_sub], ["x", "u"], ["x_next", "x_sub"])


def _diag(value: float | list[float], size: int) -> np.ndarray:
    return np.diag(np.full(size, float(value)) if np.isscalar(value) else np.asarray(value, float))


def linearisation(system: System, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) = (df/dx, df/du) at (x, u)."""
    jac = ca.Function(
        "AB",
        [system.x_sym, system.u_sym],
        [ca.jacobian(system.f_expr, system.x_sym), ca.jacobian(system.f_expr, system.u_sym)],
    )
    A, B = jac(x, u)
    return np.array(A), np.array(B)


def minimal_coordinates(system: System, x_des: np.ndarray) -> np.ndarray:
    """T (nx x 2m): state perturbations tangent to the grasp constraint, dx = T dz, z = (x_O, v_O).

    Under the rigid grasp q is a function of x_O, with dq = K dx_O and
    K = (dq/dt)/(dv_O) (dv_O/dx_O_dot) = (df_3/dv_O) J_Or at the goal.
    """
    m = system.m
    A, _ = linearisation(system, x_des, np.zeros(system.nu))
    dq_dv = A[2 * m :, m : 2 * m]
    dxO_dv = A[:m, m : 2 * m]  # J_Or^-1
    K = dq_dv @ np.linalg.inv(dxO_dv)
    T = np.zeros((system.nx, 2 * m))
    T[:m, :m] = np.eye(m)
    T[m : 2 * m, m:] = np.eye(m)
    T[2 * m :, :m] = K
    return T


def riccati_terminal_weight(
    system: System, x_des: np.ndarray, u_des: np.ndarray, Q: np.ndarray, R: np.ndarray, h: float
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
    A, B = linearisation(system, x_des, u_des)
    T = minimal_coordinates(system, x_des)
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
    """Where each stage's variables sit in w."""

    nx: int
    nu: int
    N: int

    def x_index(self, k: int) -> slice:
        """Slice of x_k in w."""
        start = k * (self.nx + self.nu)
        return slice(start, start + self.nx)

    def u_index(self, k: int) -> slice:
        """Slice of u_k in w."""
        start = k * (self.nx + self.nu) + self.nx
        return slice(start, start + self.nu)

    @property
    def nw(self) -> int:
        """Number of decision variables."""
        return self.N * (self.nx + self.nu) + self.nx

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, nx), U (N, nu)) from w."""
        w = np.ravel(w)
        X = np.stack([w[self.x_index(k)] for k in range(self.N + 1)])
        U = np.stack([w[self.u_index(k)] for k in range(self.N)])
        return X, U

    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """w from (X, U)."""
        w = np.zeros(self.nw)
        for k in range(self.N + 1):
            w[self.x_index(k)] = X[k]
        for k in range(self.N):
            w[self.u_index(k)] = U[k]
        return w


class OptimalControlProblem:
    """The NLP of one NMPC step, built once: ``min_w J(w; p)  s.t.  lbg <= g(w; p) <= ubg``.

    Parameters ``p = [x(t_i), x_des, u_ref]``. Attributes: ``nlp`` (dict for
    ``nlpsol``, SX), ``lbw, ubw, lbg, ubg``, ``layout``, ``F`` (the RK4 step),
    ``equality`` (per constraint), ``ng_stage`` (stage-wise constraint counts, see
    :meth:`transcribe`), ``P``, ``u_ref``, ``x_des``.
    """

    def __init__(self, scenario: Scenario, system: System | None = None) -> None:
        self.scenario = scenario
        self.system = system = system or scenario.system
        ctrl = scenario.controller
        self.h, self.N = ctrl.h, ctrl.intervals
        nx, nu, N = system.nx, system.nu, self.N
        self.layout = OcpLayout(nx, nu, N)
        self.x_des = scenario.x_des()
        self.u_hold = system.holding_wrench(self.x_des)
        w = ctrl.weights
        self.u_ref = self.u_hold if w.input_cost == "offset" else np.zeros(nu)
        self.K: np.ndarray | None = None  # LQR gain of the terminal controller (P: riccati)
        self.Q, self.R = _diag(w.Q, nx), _diag(w.R, nu)
        if w.P == "riccati":
            if w.input_cost != "offset":
                raise ValueError(
                    "controller.weights.P: 'riccati' needs input_cost 'offset' (the goal is an equilibrium "
                    "of the cost only then); give P as 'Q', a number or a list instead"
                )
            self.P, self.K = riccati_terminal_weight(system, self.x_des, self.u_hold, self.Q, self.R, self.h)
        elif w.P == "Q":
            self.P = self.Q.copy()
        else:
            self.P = _diag(w.P, nx)
        self.F = rk4_step(system.f, self.h, ctrl.rk_substeps)
        self.state_set: ConstraintSet = (
            scenario.state_set if system is scenario.system else state_constraints(scenario, system)
        )
        u_lo, u_hi, self.torque_set = input_constraints(scenario, system)

        self._gamma = ctrl.collision_decay
        self._barrier = np.array(
            [self._gamma is not None and k in COLLISION_KINDS for k in self.state_set.kinds], bool
        )
        self._s_lo, self._s_hi = self.state_set.tightened(ctrl.backoff)
        self.nlp, self.lbg, self.ubg, self.equality, self.ng_stage = self.transcribe(ca.SX)
        lbw, ubw = np.full(self.layout.nw, -np.inf), np.full(self.layout.nw, np.inf)
        for k in range(N):
            lbw[self.layout.u_index(k)], ubw[self.layout.u_index(k)] = u_lo, u_hi
        self.lbw, self.ubw = lbw, ubw
        self.objective = ca.Function("J", [self.nlp["x"], self.nlp["p"]], [self.nlp["f"]])

    def transcribe(self, sym: type = ca.SX) -> tuple[dict, np.ndarray, np.ndarray, list[bool], list[int]]:
        """The NLP with ``sym`` (SX: every function inlined; MX: calls to F and the constraints).

        Constraint order is stage-wise, ``[gap_0, c_0, gap_1, c_1, ..., gap_{N-1}, c_{N-1}, c_N]``
        with ``gap_k = x_{k+1} - F(x_k, u_k)`` and ``c_k`` depending on ``(x_k, u_k)`` only:
        ``x_0 - x(t_i)`` (k = 0) or the path constraints of x_k (k > 0), the torques, the path
        constraints at the interior substeps, and the barrier rows
        ``h(F(x_k, u_k)) - (1 - gamma) h(x_k)``. Returns
        ``(nlp, lbg, ubg, equality, ng_stage)`` with ``ng_stage[k] = len(c_k)``.
        """
        nx, nu, N = self.system.nx, self.system.nu, self.N
        F = (
            self.F
            if sym is ca.SX
            else rk4_step(self.system.f, self.h, self.scenario.controller.rk_substeps, sym)
        )
        W = sym.sym("w", self.layout.nw)
        p = sym.sym("p", 2 * nx + nu)
        x0, xd, ur = p[:nx], p[nx : 2 * nx], p[2 * nx :]
        Xs = [W[self.layout.x_index(k)] for k in range(N + 1)]
        Us = [W[self.layout.u_index(k)] for k in range(N)]
        Qd, Rd, Pd = ca.DM(self.Q), ca.DM(self.R), ca.DM(self.P)
        barrier, s_lo, s_hi, gamma = self._barrier, self._s_lo, self._s_hi, self._gamma
        node = ~barrier  # rows checked plainly at the nodes (all, without the barrier)
        rows: list[tuple] = []  # (expr, lower, upper, equality)
        ng_stage = []
        J = 0
        for k in range(N + 1):
            start = len(rows)
            if k < N:
                x_next, x_sub = F(Xs[k], Us[k])
                rows.append((Xs[k + 1] - x_next, np.zeros(nx), np.zeros(nx), True))
                gap_rows = 1
            else:
                gap_rows = 0
            if k == 0:
                rows.append((Xs[0] - x0, np.zeros(nx), np.zeros(nx), True))
            else:
                rows.append(
                    (
                        self.state_set.function(Xs[k])[np.nonzero(node)[0].tolist()],
                        s_lo[node],
                        s_hi[node],
                        False,
                    )
                )
            if k < N:
                if self.torque_set is not None:
                    rows.append(
                        (
                            self.torque_set.function(Xs[k], Us[k]),
                            self.torque_set.lower,
                            self.torque_set.upper,
                            False,
                        )
                    )
                substeps = self.scenario.controller.rk_substeps
                idx = np.nonzero(barrier)[0].tolist()
                h_now = self.state_set.function(Xs[k])[idx] if idx else None
                for j in range(substeps - 1):  # between the nodes
                    g_sub = self.state_set.function(x_sub[:, j])
                    rows.append((g_sub[np.nonzero(node)[0].tolist()], s_lo[node], s_hi[node], False))
                    if idx:  # the barrier at the substep, with the decay of its fraction of h
                        gamma_j = 1 - (1 - gamma) ** ((j + 1) / substeps)
                        rows.append(
                            (
                                g_sub[idx] - (1 - gamma_j) * h_now,
                                gamma_j * s_lo[barrier],
                                s_hi[barrier],
                                False,
                            )
                        )
                if idx:  # (h_{k+1} - lo) >= (1 - gamma) (h_k - lo)
                    h_next = self.state_set.function(x_next)[idx]
                    rows.append((h_next - (1 - gamma) * h_now, gamma * s_lo[barrier], s_hi[barrier], False))
                e, du = Xs[k] - xd, Us[k] - ur
                J += self.h * (e.T @ Qd @ e + du.T @ Rd @ du)
            else:
                eN = Xs[N] - xd
                J += eN.T @ Pd @ eN
                alpha = self.scenario.controller.weights.terminal_alpha
                if alpha is not None:
                    rows.append((eN.T @ Pd @ eN, np.array([-np.inf]), np.array([alpha]), False))
            sizes = [r[0].shape[0] for r in rows[start:]]
            ng_stage.append(sum(sizes[gap_rows:]))
        g = ca.vertcat(*[r[0] for r in rows])
        lbg = np.concatenate([r[1] for r in rows])
        ubg = np.concatenate([r[2] for r in rows])
        eq = [r[3] for r in rows for _ in range(r[0].shape[0])]
        return {"x": W, "p": p, "f": J, "g": g}, lbg, ubg, eq, ng_stage

    def interval_constraints(self, margin: float) -> tuple[ca.Function, np.ndarray, np.ndarray]:
        """(c(x, u), lower, upper): the path constraints over one interval run from (x, u).

        The state constraints at the interior substeps and at F(x, u), tightened by
        ``margin`` (as ``backoff``, plainly: collisions as h >= 0, no barrier), and the
        torques: what the plant meets over the next sampling period if the prediction
        model is exact. A solver whose plan is only approximately admissible (``rti``)
        checks its first input with it.
        """
        x, u = ca.SX.sym("x", self.system.nx), ca.SX.sym("u", self.system.nu)
        x_next, x_sub = self.F(x, u)
        states = [x_sub[:, j] for j in range(x_sub.shape[1])] + [x_next]
        lo, hi = self.state_set.tightened(margin)
        rows = [self.state_set.function(s) for s in states]
        lows, highs = [lo] * len(states), [hi] * len(states)
        if self.torque_set is not None:
            rows.append(self.torque_set.function(x, u))
            lows.append(self.torque_set.lower)
            highs.append(self.torque_set.upper)
        fn = ca.Function("interval_constraints", [x, u], [ca.vertcat(*rows)], ["x", "u"], ["c"])
        return fn, np.concatenate(lows), np.concatenate(highs)

    def terminal_input(self, x: np.ndarray) -> np.ndarray:
        """u_f: the LQR terminal controller u_des - K e (the holding wrench without a Riccati P), in U."""
        u = self.u_hold.copy() if self.K is None else self.u_hold - self.K @ (x - self.x_des)
        lo, hi = self.lbw[self.layout.u_index(0)], self.ubw[self.layout.u_index(0)]
        return np.clip(u, lo, hi)

    def parameters(self, x0: np.ndarray) -> np.ndarray:
        """p for a measured state."""
        return np.concatenate([x0, self.x_des, self.u_ref])

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """A cold start: hold the measured state with the holding wrench."""
        X = np.tile(x0, (self.N + 1, 1))
        U = np.tile(
            np.clip(self.u_hold, self.lbw[self.layout.u_index(0)], self.ubw[self.layout.u_index(0)]),
            (self.N, 1),
        )
        return self.layout.pack(X, U)

    def shifted_guess(self, w: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Warm start: the previous plan shifted by one interval, the last input repeated."""
        X, U = self.layout.unpack(w)
        U = np.vstack([U[1:], U[-1:]])
        X = np.vstack([X[1:], np.array(self.F(X[-1], U[-1])[0]).T])
        X[0] = x0
        return self.layout.pack(X, U)
