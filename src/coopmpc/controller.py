"""The sampled-data NMPC loop of eq. (control_input_star), with a safe fallback.

At each sampling time t_i: take x(t_i), solve the OCP warm-started from the shifted
previous solution, and apply the first input over [t_i, t_i + h). The OCP's state
constraints are softened (:class:`~coopmpc.ocp.SoftConstraints`), so a measured state the
model did not foresee still has a plan: the one that violates the constraints least.
Such a sample is *softened* (its slack and the rows it relaxes are reported) and its
input applied. If the solver fails outright (its own failure, a time limit, a
non-finite plan), the controller brakes (:class:`~coopmpc.braking.Brake`): it brings the
team to rest holding the object, with inputs in U, by the braking action that keeps
the nearest constraint furthest inside; a *fallback*. The controller never raises on a
failed solve and never returns a non-finite input. Every sample that is not a plain
success carries a diagnosis: the solver's status, the slack, the relaxed rows and the
state constraints nearest their bounds at the measured state.

The situation may change while the loop runs: :meth:`Controller.set_goal`,
:meth:`~Controller.set_obstacles` and :meth:`~Controller.set_parameters` take effect
at the next sample, with no rebuild and no compile (they change the OCP's runtime
parameters and bounds); the warm start is kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from coopmpc.braking import Brake, stop_interval
from coopmpc.codegen import NumpyCall, compile_functions, wait_for_compiler
from coopmpc.constraints import COLLISION_KINDS, bound_scale, obstacle_env
from coopmpc.estimation import LoadEstimator
from coopmpc.guide import Guide
from coopmpc.ocp import OptimalControlProblem
from coopmpc.solvers import Backend, Solution


@dataclass
class StepInfo:
    """What happened at one sampling time: the input, the solver's status, whether the
    solve succeeded, was softened (``slack``: its largest relative slack) or failed
    (``fallback``: the controller braked), and for every sample but a plain success a
    ``diagnosis`` (:meth:`Controller.diagnose`)."""

    u: np.ndarray
    status: str
    success: bool
    fallback: bool
    solve_time: float
    iterations: int
    objective: float
    softened: bool = False
    slack: float = 0.0
    diagnosis: dict[str, Any] = field(default_factory=dict)
    estimate: np.ndarray | None = None  # the load estimator's, when there is one (and its std)
    estimate_std: np.ndarray | None = None
    reference_time: float = float("nan")  # the guide's reference time tau tracked (NaN: no guide)
    prep_time: float = float("nan")  # s, the preparation before the measurement (NaN: none)
    feedback_time: float = float("nan")  # s, from the measurement to step's return: the latency


def prediction_error_margin(ocp: OptimalControlProblem) -> ca.Function:
    """``(x, env, prediction) -> (e, margin)``: the state rows' prediction error at the measured
    state x and the margin it asks for (:class:`PredictionErrorMargin`), ``prediction`` being
    ``[g_pred; e_max; e_last; factor]`` (one input: what :meth:`PredictionErrorMargin.predict`
    made before the measurement).

    ``e = |g(x, env) - g_pred|``, a clearance row's relative to ``1 + max(h, 0)``, and
    ``margin = factor * (max(e_max, e) + max(e - e_last, 0))`` with ``e_max`` the largest errors
    of the window that stay in it and ``e_last`` the last sample's (zeros before the first)."""
    g_fn = ocp.state_set.function
    x, env = ca.SX.sym("x", g_fn.sparsity_in(0)), ca.SX.sym("env", g_fn.sparsity_in(1))
    n = g_fn.size1_out(0)
    prediction = ca.SX.sym("prediction", 3 * n + 1)
    g_pred, e_max, e_last, factor = ca.vertsplit(prediction, [0, n, 2 * n, 3 * n, 3 * n + 1])
    g = g_fn(x, env)
    near = [k in COLLISION_KINDS for k in ocp.state_set.kinds]
    scale = ca.vertcat(*[1 + ca.fmax(g[i], 0) if near[i] else ca.SX(1) for i in range(n)])
    e = ca.fabs(g - g_pred) / scale
    margin = factor * (ca.fmax(e_max, e) + ca.fmax(e - e_last, 0))
    return ca.Function(
        "prediction_error_margin",
        [x, env, prediction],
        [e, margin],
        ["x", "env", "prediction"],
        ["e", "margin"],
    )


class PredictionErrorMargin:
    """Tightens the state constraints by the model's observed prediction error.

    At every sample the state the model predicted from the last measurement and input,
    ``F(x_{i-1}, u_{i-1})``, is compared with the one measured, row by row of the state
    constraints: ``e_i = |g(x_i) - g(F(x_{i-1}, u_{i-1}))|`` (for a clearance row relative
    to ``1 + h``: the clearance h grows with the distance, its error with it, and what
    matters is the error near contact). The OCP's bounds are moved inwards by
    ``factor * (max(e) + max(e_i - e_{i-1}, 0))`` over the last ``window`` samples (the
    situation's ``state_margin``; the second term anticipates an error still growing, as
    at the start of a motion), so that a plant that keeps leaving the prediction (a heavier
    object, a push, a delay) is kept inside its bounds by the margin it has shown it needs.
    Before the first comparison (the first sample) the margin is ``initial`` of each
    row's bound size: nothing is known yet of the model's error, and the first input,
    from rest and at full acceleration, is where a wrong load shows most. With a perfect
    model e is the prediction's RK4 integration error alone (1e-3 of a speed bound at most
    on paper-1, accelerating hard), and little changes. An empirical bound from data, not
    a guarantee: a mismatch that grows faster than the margin learns can still cross a
    bound (the slacks then keep the OCP solvable).

    What needs no measurement (the prediction, the window's largest errors) is made by
    :meth:`predict`, which a loop calls after applying the input (``Controller.prepare``);
    :meth:`observe` makes it itself if it was not. The measurement's part is one call of
    :func:`prediction_error_margin`.

    ``compile``: its two functions of every sample (the margin at the measurement, and the
    model's sample with the rows at its end) compiled, as a compiling back-end's (CasADi's VM
    until built).
    """

    def __init__(
        self,
        ocp: OptimalControlProblem,
        factor: float = 2.0,
        window: int = 50,
        initial: float = 0.05,
        compile: bool = False,
        wait_for_compiler: bool = False,
    ) -> None:
        self.ocp, self.factor, self.initial = ocp, factor, initial
        self.window = window
        self.errors: np.ndarray | None = None  # the last ``window`` errors, a ring (window, rows)
        self.count = 0  # errors observed so far
        self.last: tuple[np.ndarray, np.ndarray] | None = None
        #: :meth:`predict`'s: (what it was made with, the obstacles' env, [g predicted, e_max,
        #: e_last, factor], the count it was made at); None until the next input's prediction
        self._predicted: tuple | None = None
        self._envs: tuple | None = None  # (the obstacles' centres and shapes, their env, tiled)
        # the margin at the measurement, and the sample F(x, u, theta) with g at its end (the
        # brake's stop_interval, so one library): evaluated at every sample, compiled with the
        # back-end's code
        functions = [prediction_error_margin(ocp), stop_interval(ocp)] if factor else []
        if compile and factor:
            functions = compile_functions(functions, wait_for_compiler)
        self.compiled = tuple(functions) if compile else ()  # what it compiles
        self._margin, self._interval = (NumpyCall(f) for f in functions) if factor else (None, None)

    def observe(self, x: np.ndarray) -> np.ndarray | None:
        """The margin for this sample, having measured x (None: no change)."""
        ocp = self.ocp
        if self.factor == 0:
            return None
        if self.last is None:  # the prior: a share of every bound
            cs = ocp.current_state_set
            return self.initial * bound_scale(cs.lower, cs.upper)
        s, cs = ocp.situation, ocp.current_state_set
        now = (s.theta, cs, s.obstacle_center, s.obstacle_shape)
        held = self._predicted
        if (
            held is None
            or held[3] != self.count
            or any(a is not b for a, b in zip(held[0], now, strict=True))
        ):
            self.predict()  # not prepared, or the load, the bounds or the obstacles changed since
        _, env, prediction, _ = self._predicted
        e, margin = self._margin(x, env, prediction)
        if not np.all(np.isfinite(e)):
            return None
        if self.errors is None:
            self.errors = np.zeros((self.window, len(e)))
        self.errors[self.count % self.window] = e
        self.count += 1
        return margin

    def applied(self, x: np.ndarray, u: np.ndarray) -> None:
        """The input decided at the measured state x (what the next prediction starts from)."""
        self.last = (np.array(x, float), np.array(u, float))
        self._predicted = None

    def predict(self) -> None:
        """What the next :meth:`observe` compares with, made before the measurement: g at
        F(x_{i-1}, u_{i-1}) with the load, the bounds and the obstacles in force, and the largest
        errors of the window that stay in it (all but the oldest once the window is full)."""
        if self.factor == 0 or self.last is None:
            return
        ocp = self.ocp
        x_prev, u_prev = self.last
        s, cs = ocp.situation, ocp.current_state_set
        held = (s.theta, cs, s.obstacle_center, s.obstacle_shape)
        envs = self._envs
        if envs is None or envs[0] is not s.obstacle_center or envs[1] is not s.obstacle_shape:
            # formed again only when the obstacles change: stop_interval's check points take an
            # env column each
            env = obstacle_env(s.obstacle_center, s.obstacle_shape)
            tiled = np.tile(env[:, None], (1, ocp.config.checks))
            envs = self._envs = (s.obstacle_center, s.obstacle_shape, env, tiled)
        env, checks = envs[2], ocp.config.checks
        g = self._interval(x_prev, u_prev, s.theta, envs[3])[1]
        n, count, ring = len(cs.lower), self.count, self.errors
        e_max = np.zeros(n)
        if count:
            # the errors that stay: all so far, or once the window is full all but the oldest,
            # which the next takes the place of
            oldest = count % self.window if count >= self.window else count
            for kept in (ring[:oldest], ring[oldest + 1 : min(count, self.window)]):
                if len(kept):
                    np.maximum(e_max, kept.max(axis=0), out=e_max)
        e_last = ring[(count - 1) % self.window] if count else np.zeros(n)
        prediction = np.concatenate([g.reshape(n, checks)[:, -1], e_max, e_last, [self.factor]])
        self._predicted = (held, env, prediction, count)


class Controller:
    """NMPC controller: a plain object with a ``step(x) -> StepInfo``.

    ``error_margin``: (factor, window, initial) of the :class:`PredictionErrorMargin` (factor 0: off).
    ``estimator``: a :class:`~coopmpc.estimation.LoadEstimator` whose estimate of the object's
    parameters (mass, wrench, centre of mass) the OCP takes at every sample, after the
    prediction error of the last sample has been measured with the estimate then in force
    (so the margin covers the error the estimate left); the goal's holding wrench u_des and
    the terminal weight follow the estimated load.
    ``guide``: a :class:`~coopmpc.guide.Guide` whose reference the cost tracks over the
    horizon (set before each solve); None regulates to the goal.
    ``check_stop``: a solved plan's first input is applied only if the state it leads to (on
    the model) still has a braking stop that comes to rest inside every bound
    (:meth:`~coopmpc.braking.Brake.stop_after`); otherwise the team brakes from where it is
    (a fallback, ``diagnosis['refused']`` naming the nearest constraint). A rescue that
    fails later, for instance cut by a time limit, then finds a stop. Its stops are bounded
    (``Brake(bounded=True)``): the braking law bends the object's deceleration to keep the
    state bounds, so a plan that slides along a bound keeps a stop.
    """

    def __init__(
        self,
        ocp: OptimalControlProblem,
        backend: Backend,
        error_margin: tuple[float, int, float] = (2.0, 50, 0.05),
        estimator: LoadEstimator | None = None,
        guide: Guide | None = None,
        check_stop: bool = False,
    ) -> None:
        self.ocp = ocp
        self.backend = backend
        self.check_stop = check_stop
        options = getattr(backend, "options", {})
        self.brake = Brake(
            ocp,
            time_limit=getattr(backend, "time_limit", None),
            bounded=check_stop,
            compile=bool(options.get("compile")),
            wait_for_compiler=bool(options.get("wait_for_compiler")),
        )
        self.margin = PredictionErrorMargin(
            ocp,
            *error_margin,
            compile=bool(options.get("compile")),
            wait_for_compiler=bool(options.get("wait_for_compiler")),
        )
        self.estimator = estimator
        self.guide = guide
        self.plan: np.ndarray | None = None  # last applied plan's w
        self.lam: np.ndarray | None = None
        self.plan_age = 0  # samples since the plan was computed (its input index now)
        #: the next sample's warm start and multipliers and the plan's age then, once prepared
        self._prepared: tuple[np.ndarray, np.ndarray | None, int] | None = None
        self._prep_time = float("nan")

    def wait_for_compiler(self) -> None:
        """Wait for what the controller's own parts (the error margin, the brake, the load
        estimator) compile in the background; the back-end's are :func:`~coopmpc.solvers.prebuild`'s."""
        parts = (self.margin, self.brake, self.estimator)
        wait_for_compiler(f for part in parts if part is not None for f in part.compiled)

    def set_goal(self, pose: np.ndarray, q_des: np.ndarray | None = None) -> None:
        """A new goal pose of the object (q_des by inverse kinematics unless given)."""
        self.ocp.set_goal(pose, q_des)

    def set_obstacles(self, **obstacles: np.ndarray) -> None:
        """Where the obstacles are now: ``centers`` (Z, 3), ``velocities`` (Z, 3), ``shapes``
        (Z, 3, 3), any of them (see :meth:`~coopmpc.ocp.OptimalControlProblem.set_obstacles`)."""
        self.ocp.set_obstacles(**obstacles)

    def set_parameters(self, **values: object) -> None:
        """Weights, load, barrier decay, slack weight or bounds by name (see
        :meth:`~coopmpc.ocp.OptimalControlProblem.set_parameters`)."""
        self.ocp.set_parameters(**values)

    def _warm_start(self, x0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, int] | None:
        """The last plan shifted to the next sample, with its multipliers and its age then: its
        first state x0, or the plan's own prediction of it (None). None if there is no plan,
        or it is older than the horizon (the cold start then needs the measurement)."""
        ocp = self.ocp
        if self.plan is None or self.plan_age + 2 > ocp.N:
            return None
        age = self.plan_age + 1
        guess = self.plan
        for _ in range(age):
            # the new last state through the brake's stop interval, compiled with the back-end
            guess = ocp.shifted_guess(guess, x0, self.brake.next_state)
        return guess, (self.lam if age == 1 else None), age

    def prepare(self) -> None:
        """The next sample's preparation, which needs no measurement: the error margin's
        prediction, the warm start (the last plan shifted one interval, its first state the
        plan's prediction) and, for a back-end
        with a preparation phase (``rti``: the linearisation there), that phase. A loop of your
        own calls it after applying the input; :meth:`step` then does only the feedback.
        Without it, :meth:`step` does both after the measurement, with the measured state as
        the first state of the warm start (what :func:`coopmpc.simulate` does: see
        docs/solvers.md for why)."""
        start = time.perf_counter()
        self.margin.predict()
        self._prepared = self._warm_start(None)
        if self._prepared is not None:
            backend_prepare = getattr(self.backend, "prepare", None)
            if backend_prepare is not None:
                backend_prepare(*self._prepared[:2])
        self._prep_time = time.perf_counter() - start

    def _solve(self, x: np.ndarray) -> Solution:
        """The feedback of the prepared sample at the measured state x; unprepared, the solve
        from the warm start with x as its first state (the cold start from x without a plan)."""
        ocp = self.ocp
        prepared, self._prepared = self._prepared, None
        if prepared is None:
            start = self._warm_start(x)
            if start is None:
                return self.backend.solve(x, ocp.initial_guess(x), None)
            guess, lam, self.plan_age = start
            return self.backend.solve(x, guess, lam)
        guess, lam, self.plan_age = prepared
        backend_feedback = getattr(self.backend, "feedback", None)
        if backend_feedback is not None:
            return backend_feedback(x)
        guess = guess.copy()
        guess[ocp.layout.x_index(0)] = x
        return self.backend.solve(x, guess, lam)

    def diagnose(self, x: np.ndarray, sol: Solution) -> dict[str, Any]:
        """The solver's status, the slack and the three most relaxed rows of the plan, and the
        three state constraints nearest (or beyond) their bounds at the measured state x."""
        ocp = self.ocp
        s, cs = ocp.situation, ocp.current_state_set
        g = cs(x, obstacle_env(s.obstacle_center, s.obstacle_shape))
        out: dict[str, Any] = {
            "status": sol.status,
            "slack": sol.max_slack,
            "nearest": [[name, margin] for name, margin in cs.nearest(g)],
        }
        if sol.softened:
            top = np.argsort(sol.slack)[::-1][:3]
            out["relaxed"] = [[ocp.soft.names[k], float(sol.slack[k])] for k in top if sol.slack[k] > 0]
        return out

    def step(self, x: np.ndarray) -> StepInfo:
        """Compute the input to apply over the next sampling period from the measured state
        (the feedback of the sample :meth:`prepare` prepared, if it was)."""
        prep_time, self._prep_time = self._prep_time, float("nan")
        start = time.perf_counter()
        ocp = self.ocp
        margin = self.margin.observe(x)
        if margin is not None:
            ocp.set_state_margin(margin)
        if self.estimator is not None:
            ocp.set_parameters(theta=self.estimator.observe(x))
        tau = None if self.guide is None else self.guide.update(x)
        sol = self._solve(x)
        u = sol.w[ocp.layout.u_index(0)]
        solved = (sol.success or sol.softened) and bool(np.all(np.isfinite(u)))
        if solved:
            self.plan, self.lam, self.plan_age = sol.w, sol.lam_g, 0
        status, refused = sol.status, None
        if solved and self.check_stop and np.all(np.isfinite(x)):
            kept, nearest, margin = self.brake.stop_after(x, u)
            if not kept:
                refused = {"nearest": nearest, "margin": margin}
                status = f"{sol.status}; refused: no stop from the state it leads to keeps every bound"
        applied = solved and refused is None
        info = StepInfo(
            u,
            status,
            sol.success and applied,
            not applied,
            sol.solve_time,
            sol.iterations,
            sol.objective,
            softened=sol.softened and applied,
            slack=sol.max_slack,
            reference_time=np.nan if tau is None else tau,
            prep_time=prep_time,
        )
        if info.success:
            self._applied(x, info, start)
            return info
        info.diagnosis = self.diagnose(x, sol)
        if refused is not None:
            info.diagnosis["status"], info.diagnosis["refused"] = status, refused
        if not applied:
            if np.all(np.isfinite(x)):
                braking = self.brake.choose(x, u)
                info.u = braking.u
                info.diagnosis["brake"] = {
                    "by": braking.by,
                    "rate": braking.rate,
                    "nearest": braking.nearest,
                    "margin": braking.margin,
                }
            if not np.all(np.isfinite(info.u)):
                info.u = np.clip(ocp.u_hold, ocp.u_lower, ocp.u_upper)
        self._applied(x, info, start)
        return info

    def _applied(self, x: np.ndarray, info: StepInfo, start: float) -> None:
        """The input decided at the measured state x (what the next prediction starts from),
        ``start`` the time the measurement came: the feedback time runs to here, the return."""
        self.margin.applied(x, info.u)
        if self.estimator is not None:
            self.estimator.applied(x, info.u)
            info.estimate, info.estimate_std = self.estimator.estimate, self.estimator.std
        info.feedback_time = time.perf_counter() - start
