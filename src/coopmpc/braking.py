"""The controller's fallback when no admissible plan exists: brake to rest, verified on the model.

A failed solve (the solver's own failure, a time limit, a non-finite plan) leaves the
controller without a plan it can trust. It then brakes: the object's velocity is
brought to zero at a rate k while the team keeps holding it,

    G^T u = g~(x) + C~(x) v_O - k M~(x) v_O,   u = G (G^T G)^-1 G^T u   (least-norm load sharing),

so that on the model ``M~ v_O' = -k M~ v_O``: the velocity decays as ``exp(-k t)`` and the
object stops within ``|v_O| / k`` of where it is (eq. coupled_dynamics of the paper with the
closed-chain terms M~, C~, g~ and the grasp matrix G). Inputs are kept in U (clipped to the
box, or the braking part scaled down until the torques hold). Which rate: every candidate
rate is simulated on the model (the OCP's RK4 step, obstacles moving as predicted) until
the team is at rest or for ``horizon`` seconds, and the one that keeps every bound for the
most samples (all of them, if any stop does), then whose nearest state constraint
(:meth:`~coopmpc.constraints.ConstraintSet.margins`) stays furthest inside its bound, is
applied; it never steers toward the goal.

When no rate's stop keeps every bound all the way (an arm nearing a singularity as the object
slows, where joint speeds grow), a short braking OCP (:class:`BrakingOcp`) is solved: the
controller's OCP, same horizon, constraints, bounds and margins, with the cost of a stop where
the team is (:func:`braking_situation`). Its first input is applied if its plan keeps every
state constraint within its real bounds on the model over the horizon (slack on the tightened
bounds allowed); otherwise the rates decide as above.

A stop is sought only once a solve failed, so nothing above ensures that one exists then:
a plan can lead, sample by sample, into a state no stop keeps inside the bounds (an arm
driven toward its singularity, a joint too fast to slow before its bound), and a rescue
that runs out of time leaves the controller there. :meth:`Brake.stop_after` checks, before
a plan's first input is applied, that from the state it leads to some rate's stop comes to
rest inside every bound (the controller's ``check_stop``); a plan that fails the check is
not applied, and the team brakes from where it is, which the check at the sample before
found it could. Its stops are bounded (``Brake(bounded=True)``): at every step the object's
acceleration is the one nearest to ``-k v`` whose inputs lie in U and under which every state
row keeps its bound (:func:`bounded_acceleration`, one small QP), so that a plan sliding along
a bound, or a stop whose plain braking saturates the inputs, still has a stop. Without the
check the law is the plain one above.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial

import casadi as ca
import daqp
import numpy as np

from coopmpc.codegen import NumpyCall, compile_functions
from coopmpc.constraints import OBSTACLE_ENV, obstacle_env, row_rates
from coopmpc.ocp import OptimalControlProblem, Situation, rk4_step
from coopmpc.solvers import Solution, make_backend
from coopmpc.solvers.condensing import DAQP_INF
from coopmpc.system import System

RATES = (0.5, 1.0, 2.0, 4.0)  # 1/s
#: the braking OCP's weight on the object's velocity (stage and terminal, per (m/s)^2 and
#: (rad/s)^2), and the share of the controller's input weights it keeps
STOP_WEIGHT, STOP_INPUT_SHARE = 100.0, 1e-3
#: the object's speed (norm of its velocity, m/s and rad/s) below which a stop is at rest
REST_SPEED = 1e-4


#: the share of a state row's bound size that a bounded stop keeps clear of the bound
BOUND_RESERVE = 0.02


@dataclass(frozen=True)
class RowRates:
    """The state rows g at one state, their bounds, and their rates as affine functions of the
    object's acceleration a (:func:`~coopmpc.constraints.row_rates`): ``g' = dg + Dg a``, and
    ``g'' = ddg + Ddg a`` for the rows marked ``second`` (all but the joint speeds)."""

    g: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    dg: np.ndarray
    Dg: np.ndarray
    ddg: np.ndarray
    Ddg: np.ndarray
    second: np.ndarray
    scale: np.ndarray  # each row's bound size (bound_scale)


def bounded_acceleration(
    a: np.ndarray,
    M: np.ndarray,
    rows: RowRates,
    rate: float,
    inputs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> np.ndarray:
    """The object's acceleration nearest to ``a`` (in the metric of the inertia M) whose
    inputs ``u = B a + b`` lie in the box ``[u_lo, u_hi]`` (``inputs = (B, b, u_lo, u_hi)``,
    hard) and under which the state rows keep their bounds (soft), one small QP:

    - a row of the second order (a position, a clearance, a determinant) that approaches a
      bound, room r > 0 and ``r' < 0``, must decelerate enough to stop short of the bound by
      ``BOUND_RESERVE`` of its size: ``r'' >= r'^2 / (r - reserve)`` (the reserve at most half
      the room), which keeps it half its room beyond the reserve while ``r''`` holds;
    - a row of the first order (a joint speed) may approach its bound only as its room decays
      at ``rate``: ``r' >= -rate r`` (a control barrier function).

    A row whose room is gone already, or on which a cannot act, is left out. The state rows'
    slack has an exact (l1) penalty of 1e6 times the inertia: none where the rows can all be
    kept, and where they conflict the acceleration that breaks them least is taken. ``a``
    itself when it keeps every row and its inputs the box; ``a`` too when the QP fails (then
    the caller's clipping to U acts)."""
    g, dg, second = rows.g, rows.dg, rows.second
    with np.errstate(invalid="ignore", divide="ignore"):
        # every row's lower side, then its upper side, each with a bound and room left; a
        # position moving away from its bound needs no row
        room_lo, room_hi = g - rows.lower, rows.upper - g
        k_lo = np.flatnonzero(np.isfinite(room_lo) & (room_lo > 0) & (~second | (dg < 0)))
        k_hi = np.flatnonzero(np.isfinite(room_hi) & (room_hi > 0) & (~second | (dg > 0)))
        row = np.concatenate([k_lo, k_hi])
        sign = np.concatenate([np.ones(len(k_lo)), -np.ones(len(k_hi))])
        room = np.concatenate([room_lo[k_lo], room_hi[k_hi]])
        second = second[row]
        speed = sign * dg[row]
        reserve = np.minimum(BOUND_RESERVE * rows.scale[row], 0.5 * room)
        stop = speed**2 / (room - reserve) - sign * rows.ddg[row]
        barrier = -rate * room - sign * dg[row]
    A_k = sign[:, None] * np.where(second[:, None], rows.Ddg[row], rows.Dg[row])
    need_k = np.where(second, stop, barrier)
    size = np.sqrt(np.einsum("ij,ij->i", A_k, A_k))  # each row's norm
    acts = size > 1e-9
    A_rows, need = A_k[acts] / size[acts, None], need_k[acts] / size[acts]
    B, b, u_lo, u_hi = inputs
    u = B @ a + b
    if np.all(A_rows @ a >= need) and np.all(u >= u_lo) and np.all(u <= u_hi):
        return a
    n, nr, nu = len(a), len(A_rows), len(b)
    inertia = np.trace(M) / n
    H = np.zeros((n + nr, n + nr))
    H[:n, :n] = M
    H[range(n, n + nr), range(n, n + nr)] = 1e-6 * inertia
    f = np.concatenate([-M @ a, np.full(nr, 1e6 * inertia)])  # l1: exact while it can be kept
    A = np.zeros((nu + 2 * nr, n + nr))
    A[:nu, :n] = B  # the inputs in the box
    A[nu : nu + nr, :n] = A_rows  # the state rows, with slack
    A[range(nu, nu + 2 * nr), list(range(n, n + nr)) * 2] = 1.0  # ... and slack >= 0
    lo = np.concatenate([u_lo - b, need, np.zeros(nr)])
    hi = np.concatenate([u_hi - b, np.full(2 * nr, np.inf)])
    solution, _, flag, _ = daqp.solve(H, f, A, np.clip(hi, None, DAQP_INF), np.clip(lo, -DAQP_INF, None))
    return np.asarray(solution[:n], float) if flag > 0 else a


def stop_interval(ocp: OptimalControlProblem) -> ca.Function:
    """``(x, u, theta, envs) -> (x_next, g)``: one sample of a predicted stop on the model (the
    OCP's RK4 step) and the state rows at its check points in time order, one column each (the
    last at x_next), with the obstacles' env at each check point (``envs``, one column each).

    Its RK4 step calls f (MX) rather than inlining it at every stage: the same values and
    speed, and the generated code holds f once (paper-2: compiled in 2.7 s against 13.6 s)."""
    cfg, rows = ocp.config, ocp.state_set.function
    F = rk4_step(ocp.system.f_param, ocp.h, cfg.rk_substeps, ca.MX, cfg.midpoints)
    x, u, theta = (ca.MX.sym(F.name_in(k), F.size1_in(k)) for k in range(3))
    x_next, x_sub = F(x, u, theta)
    points = [x_sub[:, j] for j in range(x_sub.shape[1])] + [x_next]
    envs = ca.MX.sym("envs", rows.size1_in(1), len(points))
    g = ca.horzcat(*(rows(p, envs[:, j]) for j, p in enumerate(points)))
    return ca.Function(
        "stop_interval", [x, u, theta, envs], [x_next, g], ["x", "u", "theta", "envs"], ["x_next", "g"]
    )


def _nearest(margins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest of the rows' relative margins (NaN-safe) and its row, per column of
    ``margins`` (rows x columns): the first finite minimum, or row 0 where none is finite."""
    k = np.argmin(np.where(np.isnan(margins), np.inf, margins), axis=0)
    k = np.where(np.isfinite(margins).any(axis=0), k, 0)
    return margins[k, np.arange(margins.shape[1])], k


def braking_situation(situation: Situation, system: System, x: np.ndarray) -> Situation:
    """The situation of a stop where the team is, at state x: the goal is x at rest (the
    object's pose and the joints as they are, their holding wrench the input reference), the
    cost weighs the object's velocity only (``STOP_WEIGHT``, also as the terminal weight) and
    the inputs' offset from holding lightly (``STOP_INPUT_SHARE`` of the controller's R);
    obstacles, bounds, margins and the load are the controller's."""
    m = system.m
    x_rest = np.array(x, float)
    x_rest[m : 2 * m] = 0.0
    Q = np.zeros(system.nx)
    Q[m : 2 * m] = STOP_WEIGHT
    R = STOP_INPUT_SHARE * np.asarray(situation.R_diag, float)
    return replace(situation, x_des=x_rest, Q_diag=Q, R_diag=R, P_diag=Q.copy())


class BrakingOcp:
    """The controller's OCP with the cost of a stop (:func:`braking_situation`), solved by
    IPOPT on the softened problem: same horizon, sampling, constraints and bounds (its
    generated code is the controller's OCP's, so a compiled IPOPT rescue's cache serves it),
    no terminal set, the terminal weight given. Built at the first sample that needs it."""

    def __init__(self, ocp: OptimalControlProblem, time_limit: float | None = None) -> None:
        config = replace(ocp.config, terminal_weight="given", terminal_alpha=None, parametric=True, soft=True)
        situation = braking_situation(ocp.situation, ocp.system, ocp.x_des)
        self.ocp = OptimalControlProblem(ocp.system, config, situation, ocp.obstacle_names, ocp.state_set)
        self.backend = make_backend("ipopt", self.ocp, {}, time_limit)

    def solve(self, situation: Situation, x: np.ndarray, guess: np.ndarray) -> Solution:
        """The stop from state x in the controller's situation now, from the guess ``guess``."""
        self.ocp.set_situation(braking_situation(situation, self.ocp.system, x))
        return self.backend.solve(x, guess, None)


@dataclass(frozen=True)
class Braking:
    """The braking action chosen at one sample: the input, the rate k, the nearest constraint
    along its predicted stop (name, relative margin; negative: violated), and what chose it
    (``by``): ``law`` (the rate's braking law), ``ocp`` (the braking OCP's first input; rate 0,
    the margin the nearest along its plan) or ``plan`` (rate 0: no stop stayed inside the
    bounds, and the failed plan's first input, whose next sample did best, is applied;
    :meth:`Brake.choose`)."""

    u: np.ndarray
    rate: float
    nearest: str
    margin: float
    by: str = "law"


@dataclass(frozen=True)
class Followed:
    """Where a sequence of inputs led from a state on the model (:meth:`Brake.follow`): the
    states and the inputs applied, the smallest relative margin of any state constraint along
    the way (check points included; negative: violated) and its row, the smallest over the first
    sample, and the samples that kept every bound (all of them, if every one did)."""

    states: np.ndarray
    inputs: np.ndarray
    worst: float
    row: int
    first: float
    inside: int


class Brake:
    """Brings the team to rest holding the object (see the module docstring)."""

    def __init__(
        self,
        ocp: OptimalControlProblem,
        rates: tuple[float, ...] = RATES,
        horizon: float = 2.0,
        time_limit: float | None = None,
        rest_within: float = 5.0,
        bounded: bool = False,
        compile: bool = False,
        wait_for_compiler: bool = False,
    ) -> None:
        self.ocp, self.rates, self.horizon, self.time_limit = ocp, rates, horizon, time_limit
        self.rest_within, self.bounded = rest_within, bounded
        self._stop_ocp: BrakingOcp | None = None  # built at the first sample that needs it
        functions = [stop_interval(ocp), ocp.system.coupled_param]
        if bounded:
            functions.append(row_rates(ocp.state_set, ocp.system))
        # what runs at every sample, compiled with the back-end's code (in CasADi's VM until it is
        # built): the stop interval (the controller's warm start takes its next state), and the
        # rest when a stop is predicted at every sample
        hot = len(functions) if bounded else 1
        if compile:
            functions = compile_functions(functions[:hot], wait_for_compiler) + functions[hot:]
        self.compiled = tuple(functions[:hot]) if compile else ()  # what it compiles
        self._interval_call, self._coupled, *rest = (NumpyCall(f) for f in functions)
        self._row_rates = rest[0] if rest else None
        #: the rows of the second order (all but the joint speeds), for the bounded law
        self._second = np.array([kind != "velocity" for kind in ocp.state_set.kinds])
        self._obstacles: tuple | None = None  # what _env formed, for the obstacles it was formed for
        self._static_envs: tuple[np.ndarray, np.ndarray] | None = None  # (env, its check points')
        self._kept_rate = max(rates)  # the rate whose stop :meth:`stop_after` found last

    def law(self, x: np.ndarray, rate: float, t: float = 0.0) -> np.ndarray:
        """The braking input at state x for decay rate ``rate``, in U; ``bounded``: with the
        object's acceleration bent to keep the state bounds (:func:`bounded_acceleration`,
        the obstacles ``t`` seconds from now)."""
        ocp, system = self.ocp, self.ocp.system
        m = system.m
        v = x[m : 2 * m]
        M, C, g, G, _ = self._coupled(x, ocp.situation.theta)
        G_pinv_T = G @ np.linalg.inv(G.T @ G)
        a = -rate * v
        if self.bounded:  # u = G_pinv_T (g + C v) + G_pinv_T M a
            inputs = (G_pinv_T @ M, G_pinv_T @ (g + C @ v), ocp.u_lower, ocp.u_upper)
            a = self._bounded(x, a, M, rate, t, inputs)
        wrench = g + C @ v + M @ a
        u_hold, u = G_pinv_T @ g, G_pinv_T @ wrench
        return self.into_input_set(x, u_hold, u)

    def _bounded(
        self,
        x: np.ndarray,
        a: np.ndarray,
        M: np.ndarray,
        rate: float,
        t: float,
        inputs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    ) -> np.ndarray:
        """The object's acceleration nearest to ``a`` that keeps the state bounds and the
        inputs in the box (:func:`bounded_acceleration`), the obstacles ``t`` seconds from now."""
        cs = self.ocp.current_state_set
        env, env_rate = self._env(t)
        g, dg, Dg, ddg, Ddg = self._row_rates(x, env, env_rate)
        rows = RowRates(g, cs.lower, cs.upper, dg, Dg, ddg, Ddg, self._second, cs.scale)
        return bounded_acceleration(a, M, rows, rate, inputs)

    def into_input_set(self, x: np.ndarray, u_hold: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u inside U: clipped to the box; for a torque set, u_hold + a (u - u_hold) with the
        largest a in [0, 1] (halving) whose torques hold, then clipped."""
        ocp = self.ocp
        if ocp.torque_set is not None:
            for _ in range(20):
                tau = np.array(ocp.torque_set.function(x, u)).ravel()
                if np.all(tau >= ocp.torque_lower) and np.all(tau <= ocp.torque_upper):
                    break
                u = u_hold + 0.5 * (u - u_hold)
        return np.clip(u, ocp.u_lower, ocp.u_upper)

    def _env(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The obstacles' env ``t`` seconds from now (moving as predicted) and its rate (their
        velocities in the centres' entries), formed once per situation of the obstacles (the
        shapes' inverses with it); the same arrays for every t while none moves."""
        s = self.ocp.situation
        key = (s.obstacle_center, s.obstacle_velocity, s.obstacle_shape)
        if self._obstacles is None or any(a is not b for a, b in zip(self._obstacles[0], key, strict=True)):
            centers = np.reshape(s.obstacle_center, (-1, 3))
            velocity = np.reshape(s.obstacle_velocity, (-1, 3))
            env = obstacle_env(centers, np.asarray(s.obstacle_shape, float))
            env_rate = np.zeros_like(env)
            entries = (OBSTACLE_ENV * np.arange(len(centers))[:, None] + np.arange(3)).ravel()
            env_rate[entries] = velocity.ravel()
            self._obstacles = (key, env, env_rate, entries, centers.ravel(), bool(np.any(velocity)))
        _, env, env_rate, entries, centers, moving = self._obstacles
        if moving:
            env = env.copy()
            env[entries] = centers + t * env_rate[entries]
        return env, env_rate

    def _margin(self, x: np.ndarray, t: float) -> tuple[float, int]:
        """The smallest relative margin of any state constraint at state x, ``t`` seconds from
        now (obstacles moving as predicted), and its row."""
        cs = self.ocp.current_state_set
        margin, k = _nearest(cs.margins(cs(x, self._env(t)[0]))[:, None])
        return float(margin[0]), int(k[0])

    def _at_rest(self, x: np.ndarray) -> bool:
        """Whether the object's speed at state x is below :data:`REST_SPEED`."""
        m = self.ocp.system.m
        return bool(np.linalg.norm(x[m : 2 * m]) < REST_SPEED)

    def _interval(self, x: np.ndarray, u: np.ndarray, t: float) -> tuple[np.ndarray, float, int]:
        """One sample from x with u on the model: the next state, and the smallest relative
        margin of any state constraint at its check points and its end, with its row."""
        ocp, cs = self.ocp, self.ocp.current_state_set
        checks = ocp.config.checks
        x_next, g = self._interval_call(x, u, ocp.situation.theta, self._check_envs(t))
        margins, rows = _nearest(cs.margins(g.reshape(len(cs.lower), checks)))  # every check point at once
        worst, row = np.inf, 0
        for margin, k in zip(margins.tolist(), rows.tolist(), strict=True):
            if not margin >= worst:  # also catches NaN
                worst, row = margin, k
        return x_next, worst, row

    def _check_envs(self, t: float) -> np.ndarray:
        """The obstacles' env at a sample's check points from ``t`` seconds from now on, one
        column each (the same array while none moves)."""
        h, checks = self.ocp.h, self.ocp.config.checks
        env = self._env(t)[0]
        if self._obstacles[-1]:  # moving: each check point's own
            return np.column_stack([self._env(t + (j + 1) / checks * h)[0] for j in range(checks)])
        if self._static_envs is None or self._static_envs[0] is not env:
            self._static_envs = (env, np.tile(env[:, None], (1, checks)))
        return self._static_envs[1]

    def next_state(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """F(x, u): the model's state one sample on (the load as the situation has it)."""
        return self._interval_call(x, u, self.ocp.situation.theta, self._check_envs(0.0))[0]

    def _steps(self, seconds: float | None = None) -> int:
        """The samples a predicted stop is followed for (``horizon``, or ``seconds``)."""
        return max(1, int(round((self.horizon if seconds is None else seconds) / self.ocp.h)))

    def follow(
        self,
        x: np.ndarray,
        inputs: Callable[[np.ndarray], np.ndarray] | np.ndarray,
        steps: int,
        until_rest: bool = False,
        t0: float = 0.0,
    ) -> Followed:
        """Where ``inputs`` lead from state x at time ``t0`` from now on the model over
        ``steps`` samples (the OCP's RK4 step, obstacles moving as predicted): a feedback law
        (state, ``t=`` seconds from now -> input) or a sequence of inputs, with ``until_rest``
        stopping early once the team is at rest or the state is no longer finite."""
        ocp = self.ocp
        worst, row, first, inside = np.inf, 0, np.nan, steps
        states, applied = [np.asarray(x, float)], []
        # a law may overflow near a singularity: the state then is not finite, which ends the
        # stop (until_rest) or makes its margin NaN (never admissible), so NumPy's warnings
        # would only repeat that
        with np.errstate(over="ignore", invalid="ignore"):
            for step in range(steps):
                u = inputs(x, t=t0 + step * ocp.h) if callable(inputs) else np.asarray(inputs[step], float)
                x, margin, k = self._interval(x, u, t0 + step * ocp.h)
                states.append(x)
                applied.append(u)
                if step == 0:
                    first = margin
                if not margin >= worst:  # also catches NaN
                    worst, row = margin, k
                if not margin >= 0 and inside == steps:
                    inside = step
                if until_rest and (not np.all(np.isfinite(x)) or self._at_rest(x)):
                    break
        return Followed(np.array(states), np.array(applied), worst, row, first, inside)

    def planned_stop(self, x: np.ndarray, stop: Followed, rate: float) -> Braking | None:
        """The braking OCP's first input from state x, its guess ``stop`` (the braking law's
        predicted stop at ``rate``, followed on to the horizon if it ended sooner), if it
        solved (with or without slack: its bounds are the tightened ones, by the backoff and
        the error margin) and every state constraint holds within its real bounds on the
        model along the plan (the check points included); else None. On random paper-2 scenes its
        softened plans kept 1.9 % of a clearance where every rate's stop crossed it."""
        ocp = self.ocp
        if self._stop_ocp is None:
            self._stop_ocp = BrakingOcp(ocp, self.time_limit)
        states, inputs = stop.states[: ocp.N + 1], stop.inputs[: ocp.N]
        if len(inputs) < ocp.N:
            rest = self.follow(
                states[-1], partial(self.law, rate=rate), ocp.N - len(inputs), t0=len(inputs) * ocp.h
            )
            states, inputs = np.vstack([states, rest.states[1:]]), np.vstack([inputs, rest.inputs])
        guess = ocp.layout.pack(states, inputs)
        if not np.all(np.isfinite(guess)):  # the law overflowed on the way (near a singularity)
            guess = ocp.initial_guess(x)
        sol = self._stop_ocp.solve(ocp.situation, x, guess)
        if not (sol.success or sol.softened):
            return None
        plan = self.follow(x, ocp.layout.unpack(sol.w)[1], ocp.N)
        if not plan.worst >= 0:
            return None
        u0 = sol.w[ocp.layout.u_index(0)]
        return Braking(np.array(u0, float), 0.0, ocp.current_state_set.names[plan.row], plan.worst, by="ocp")

    def predict(self, x: np.ndarray, rate: float) -> Followed:
        """The stop the braking law at ``rate`` predicts from x, followed until the team is
        at rest or for ``horizon`` seconds."""
        return self.follow(x, partial(self.law, rate=rate), self._steps(), until_rest=True)

    def stop_after(self, x: np.ndarray, u: np.ndarray) -> tuple[bool, str, float]:
        """Whether applying u at state x for one sample leaves a state from which some rate's
        stop comes to rest within ``rest_within`` seconds keeping every state constraint
        within its real bounds on the model all the way (the sample itself included, at its
        check points), trying first the rate that did last, then the faster ones; and the
        nearest constraint (name, relative margin) along the sample and the stop found, or
        along the stop that kept it furthest inside if none was found (a stop that kept every
        bound but did not come to rest in time has a margin >= 0).

        A state x already beyond a bound (a plant that left the model) is not checked: no
        input keeps what is lost, and the softened plan is the one that returns fastest. It
        counts as kept, with that bound as the nearest."""
        ocp = self.ocp
        names = ocp.current_state_set.names
        now, k = self._margin(x, 0.0)
        if now < 0:
            return True, names[k], now
        x_next, first, first_row = self._interval(x, u, 0.0)
        if not (first >= 0 and np.all(np.isfinite(x_next))):
            return False, names[first_row], first
        # whether some rate's stop does is the same in any order; the fastest come to rest
        # soonest, so their stops are the shortest to follow
        faster_first = sorted(self.rates, reverse=True)
        order = (self._kept_rate, *(r for r in faster_first if r != self._kept_rate))
        steps = self._steps(self.rest_within)
        best = (-np.inf, first_row)  # the stop whose nearest constraint stayed furthest inside
        for rate in order:
            stop = self.follow(x_next, partial(self.law, rate=rate), steps, until_rest=True, t0=ocp.h)
            worst, row = (first, first_row) if first <= stop.worst else (stop.worst, stop.row)
            if stop.worst >= 0 and self._at_rest(stop.states[-1]):
                self._kept_rate = rate
                return True, names[row], worst
            if worst > best[0]:  # NaN never is
                best = (worst, row)
        return False, names[best[1]], float(best[0])

    def choose(self, x: np.ndarray, plan_input: np.ndarray | None = None) -> Braking:
        """The braking action whose predicted stop keeps the nearest constraint furthest inside.

        A rate whose stop keeps every bound all the way is applied. When none does, the
        braking OCP's first input is, if its plan keeps every real bound (:meth:`planned_stop`).
        Otherwise only stops whose first sample (the one applied now) keeps every bound are
        chosen from, the one that keeps them longest. When no stop's first sample does (a
        state the law cannot slow inside the bounds, for instance an arm whose joint speeds
        grow as the object slows), the next sample matters most: the candidate whose first
        sample keeps its nearest constraint furthest inside is applied, among the braking
        rates and ``plan_input`` (the first input of the plan the failed solve left, if
        given, finite and in U; ``rate`` 0 in the result)."""
        ocp = self.ocp
        names = ocp.current_state_set.names
        options, stops = [], {}
        for rate in self.rates:
            stops[rate] = stop = self.predict(x, rate)
            braking = Braking(stop.inputs[0], rate, names[stop.row], stop.worst)
            options.append((stop.worst, stop.first, braking, stop.inside))
        admissible = [o for o in options if o[1] >= 0]  # whose next sample keeps every bound
        # the stop that keeps every bound longest (all the way, if any does), then the one
        # whose nearest constraint stays furthest inside
        best = max(options, key=lambda o: (o[1] >= 0, o[3], o[0] if np.isfinite(o[0]) else -np.inf))
        if best[1] >= 0 and best[3] == self._steps():
            return best[2]
        planned = self.planned_stop(x, stops[best[2].rate], best[2].rate)
        if planned is not None:
            return planned
        if admissible:
            return best[2]
        if (
            plan_input is not None
            and np.all(np.isfinite(plan_input))
            and np.all(plan_input >= ocp.u_lower)
            and np.all(plan_input <= ocp.u_upper)
        ):
            _, first, row = self._interval(x, plan_input, 0.0)
            options.append(
                (first, first, Braking(np.array(plan_input, float), 0.0, names[row], first, by="plan"), 0)
            )
        return max(options, key=lambda o: o[1] if np.isfinite(o[1]) else -np.inf)[2]
