"""Closed-loop simulation: the NMPC controller against an independent plant integration.

The plant integrates the coupled dynamics f(x, u; theta) with SciPy's adaptive DOP853
at tight tolerances (independent of the controller's fixed-step RK4) and records
``record_per_sample`` points per sampling period, so that constraints are audited
between samples too. Obstacles with a velocity move in the world, and the controller
is told where they are at every sample. The result is self-contained: besides the
trajectory it holds, at every recorded point, the values and bounds of every state
constraint, det(J_i J_i^T), the joint speeds and the grasp residual, so the analysis
never rebuilds the model. An interrupted (Ctrl-C) or failing run still writes a valid
result of the steps done, marked incomplete.
"""

from __future__ import annotations

import logging
import re
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.integrate import solve_ivp

from coopmpc import __version__, interrupts
from coopmpc.codegen import NumpyCall
from coopmpc.constraints import collision_pairs, obstacle_env, pair_name
from coopmpc.controller import Controller, StepInfo
from coopmpc.estimation import LoadEstimator
from coopmpc.guide import Guide, GuideContext, planned
from coopmpc.ocp import OptimalControlProblem
from coopmpc.result import Result
from coopmpc.solvers import BackendOptions, compiling, make_backend
from coopmpc.system import System

if TYPE_CHECKING:
    from coopmpc.build import Problem

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlantModel:
    """How the plant differs from the controller's model (the default: it does not).

    ``system``: the coupled system with the agents' true masses and inertias (None: the
    model's); ``theta``: the object's true parameters (:data:`coopmpc.object.OBJECT_PARAMETERS`;
    None: the model's); ``engine``: ``coopmpc`` (:class:`Plant`) or ``mujoco``
    (:class:`~coopmpc.mujoco_plant.MujocoPlant`, with the keyword arguments ``mujoco``);
    ``noise_std``: standard deviation of each measured state entry;
    ``input_delay``: samples between a decision and its application (the holding wrench
    at the start is applied meanwhile); a disturbance ``wrench`` on the object from
    ``disturbance_start`` on, plus a Gaussian one of ``disturbance_sigma`` drawn per sample.
    """

    system: System | None = None
    theta: np.ndarray | None = None
    engine: str = "coopmpc"
    mujoco: dict[str, Any] = field(default_factory=dict)  # MujocoPlant's keyword arguments
    noise_std: np.ndarray | None = None
    noise_seed: int = 0
    input_delay: int = 0
    wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    disturbance_start: float = 0.0
    disturbance_sigma: float = 0.0
    disturbance_seed: int = 0

    def disturbance(self, t: float, rng: np.random.Generator) -> np.ndarray:
        """The wrench on the object over the sample starting at t."""
        w = self.wrench.copy() if t >= self.disturbance_start else np.zeros(6)
        if self.disturbance_sigma > 0:
            w += rng.normal(0.0, self.disturbance_sigma, 6)
        return w


def make_plant(truth: PlantModel, system: System, theta: np.ndarray) -> Plant:
    """The plant a closed loop runs on: the model's system unless ``truth`` has its own, the
    object's parameters ``truth.theta`` (or theta), integrated by its engine."""
    true_system = truth.system or system
    true_theta = theta if truth.theta is None else truth.theta
    if truth.engine == "mujoco":
        from coopmpc.mujoco_plant import MujocoPlant  # the mujoco extra

        return MujocoPlant(true_system, theta=true_theta, **truth.mujoco)  # type: ignore[return-value]
    return Plant(true_system, theta=true_theta)


class PlantStalled(RuntimeError):
    """The plant's integration stalled (its steps shrank to nothing): the state ``x`` at time
    ``t`` where it was last reached is usually at a singular configuration."""

    def __init__(self, message: str, t: float, x: np.ndarray) -> None:
        super().__init__(message)
        self.t, self.x = t, x


class Plant:
    """The true system: ``step(x, u, t0, h)`` integrates over one sampling period.

    ``theta``: the object's true inertial parameters (default: the model's nominal ones).
    A sampling period normally takes some 30 evaluations of f; one that needs more than
    ``max_evaluations`` or ``max_seconds`` of wall time has stalled (:class:`PlantStalled`),
    which is detected within seconds instead of after a long fruitless integration.
    """

    def __init__(
        self,
        system: System,
        rtol: float = 1e-10,
        atol: float = 1e-10,
        record: int = 10,
        max_evaluations: int = 20_000,
        theta: np.ndarray | None = None,
        max_seconds: float = 10.0,
    ) -> None:
        self.f = NumpyCall(system.f_param)  # through its buffers: 7x faster than a DM call, same numbers
        self.theta = np.array(system.theta_nominal if theta is None else theta, float)  # its own copy
        self.rtol, self.atol, self.record = rtol, atol, record
        self.max_evaluations, self.max_seconds = max_evaluations, max_seconds

    def step(self, x: np.ndarray, u: np.ndarray, t0: float, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(t, x) at ``record`` points in (t0, t0 + h], the last at t0 + h."""
        f, theta = self.f, self.theta
        calls = [0]
        start = time.perf_counter()

        def rhs(t: float, y: np.ndarray) -> np.ndarray:
            calls[0] += 1
            if calls[0] > self.max_evaluations or (
                calls[0] % 256 == 0 and time.perf_counter() - start > self.max_seconds
            ):
                raise PlantStalled(
                    f"plant integration stalled at t = {t:.4f} s ({calls[0]} evaluations of f in "
                    f"{time.perf_counter() - start:.1f} s for the sample from t = {t0:.2f} s)",
                    t,
                    y.copy(),
                )
            return f(y, u, theta)[0]

        sol = solve_ivp(
            rhs,
            (t0, t0 + h),
            x,
            method="DOP853",
            rtol=self.rtol,
            atol=self.atol,
            t_eval=t0 + h * np.arange(1, self.record + 1) / self.record,
        )
        if not sol.success or not np.all(np.isfinite(sol.y)):
            raise RuntimeError(f"plant integration failed at t = {t0:.3f} s: {sol.message}")
        return sol.t, sol.y.T


def warning_kind(line: str) -> str:
    """What a CasADi warning line says, without the numbers that differ from one to the next:
    "NaN in a model evaluation", "Inf in a model evaluation", or the warning's own message
    (``WARNING("Failed to calculate multipliers")`` -> "Failed to calculate multipliers")."""
    for mark in ("NaN", "Inf"):
        if f"{mark} detected" in line:
            return f"{mark} in a model evaluation"
    message = re.search(r'WARNING\("(.*)"\)', line)
    return re.sub(r"\d+", "#", message.group(1) if message else line.strip())


@dataclass
class WarningCount:
    """How often one kind of CasADi warning came, its first line and the sample time then."""

    count: int = 0
    first: str = ""
    t_first: float | None = None


class CasadiWarnings:
    """Counts CasADi's warnings by kind instead of printing each one.

    CasADi writes a warning line to ``sys.stderr`` at every evaluation of a function that
    returns NaN (a model evaluated at a singular configuration, for instance), at every IPOPT
    solve whose multipliers it cannot recover, and so on: thousands of lines in one run.
    Inside ``with CasadiWarnings() as warned:`` every line of CasADi's is counted under its
    :func:`warning_kind` (``warned.kinds``, the first of each kept); any other output passes.
    """

    MARK = "CasADi - "

    def __init__(self) -> None:
        self.kinds: dict[str, WarningCount] = {}
        self.t: float | None = None  # the sample time the caller is at
        self._buffer = ""

    def __enter__(self) -> CasadiWarnings:
        self._stream, sys.stderr = sys.stderr, self
        return self

    def __exit__(self, *exc: object) -> None:
        self.flush()
        sys.stderr = self._stream

    def _line(self, line: str) -> None:
        if self.MARK not in line:
            self._stream.write(line + "\n")
            return
        if "KeyboardInterrupt" in line:  # IPOPT's echo of a Ctrl-C, which the run reports itself
            return
        counted = self.kinds.setdefault(warning_kind(line), WarningCount(0, line.strip(), self.t))
        counted.count += 1

    def write(self, text: str) -> int:
        if not self._buffer and "CasADi" not in text:  # not a warning (a progress bar): at once
            self._stream.write(text)
            return len(text)
        self._buffer += text
        *lines, self._buffer = self._buffer.split("\n")
        for line in lines:
            self._line(line)
        return len(text)

    def flush(self) -> None:
        if self._buffer:
            text, self._buffer = self._buffer, ""
            if self.MARK in text:
                self._line(text)
            else:
                self._stream.write(text)
        self._stream.flush()

    def summary(self) -> list[str]:
        """One line per kind of warning, the most frequent first (none if there was none)."""
        lines = []
        for kind, c in sorted(self.kinds.items(), key=lambda item: -item[1].count):
            when = "" if c.t_first is None else f", first at t = {c.t_first:.1f} s"
            what = f"reported {kind}" if kind.endswith("model evaluation") else f'warned "{kind}"'
            times = "once" if c.count == 1 else f"{c.count} times"
            lines.append(f"CasADi {what} {times}{when}: {c.first}")
        return lines

    def record(self) -> dict[str, dict]:
        """The counts for a result's meta: kind -> {count, first, t_first}."""
        return {kind: vars(c).copy() for kind, c in self.kinds.items()}


@dataclass
class Progress:
    """What a progress callback receives after every sample.

    ``controller`` is the running controller: a callback may change the situation
    through it (``set_goal``, ``set_obstacles``, ``set_parameters``) for the next sample.
    """

    step: int
    steps: int
    t: float
    info: StepInfo
    error_norm: float
    controller: Controller | None = None


class World:
    """The obstacles as they are: each moves from its initial centre at its constant velocity."""

    def __init__(self, center: np.ndarray, velocity: np.ndarray, shape: np.ndarray) -> None:
        self.center0, self.velocity, self.shape = center, velocity, shape
        self.moving = bool(np.any(velocity != 0))

    def centers(self, t: float) -> np.ndarray:
        """Obstacle centres (Z, 3) at time t."""
        return self.center0 + t * self.velocity


class _Recorder:
    """Collects the run; turns it into a :class:`Result` at any moment."""

    def __init__(
        self, problem: Problem, ocp: OptimalControlProblem, world: World, meta: dict[str, Any]
    ) -> None:
        self.problem, self.ocp, self.world, self.meta = problem, ocp, world, meta
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.samples: list[tuple[float, StepInfo]] = []
        self.goal: list[np.ndarray] = []
        self.u_bounds: list[tuple[np.ndarray, np.ndarray]] = []
        self.state_bounds: list[tuple[np.ndarray, np.ndarray]] = []  # per sample (the limits in force)
        self.torque: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (tau, lower, upper)
        self.plant_side: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # measured, applied, push
        self.guide: Guide | None = None

    def sample(
        self,
        t: float,
        x: np.ndarray,
        info: StepInfo,
        measured: np.ndarray,
        applied: np.ndarray,
        disturbance: np.ndarray,
    ) -> None:
        """Record the decision taken at t with the bounds in force then, the state the controller
        measured, the input the plant got and the wrench that pushed the object."""
        ocp = self.ocp
        self.samples.append((t, info))
        self.plant_side.append((measured, applied, np.array(disturbance)))
        self.goal.append(ocp.x_des.copy())
        self.u_bounds.append((ocp.u_lower, ocp.u_upper))
        self.state_bounds.append((ocp.current_state_set.lower, ocp.current_state_set.upper))
        if ocp.torque_set is not None:
            tau = np.array(ocp.torque_set.function(x, info.u)).ravel()
            self.torque.append((tau, ocp.torque_lower, ocp.torque_upper))

    def result(self, complete: bool, status: str, wall: float) -> Result:
        sys_, ocp, world = self.problem.system, self.ocp, self.world
        record = self.meta["record_per_sample"]
        # only the samples whose period the plant completed: 1 + S * record points, always
        S = min(len(self.samples), (len(self.x) - 1) // record)
        X = np.array(self.x[: 1 + S * record]).reshape(-1, sys_.nx)
        t = np.array(self.t[: len(X)], float)
        K = len(X)
        m, n_b, Z = sys_.m, sys_.n_bodies, len(ocp.obstacle_names)
        cs = ocp.state_set
        obs_c = np.array([world.centers(tk) for tk in t]).reshape(K, Z, 3)
        obs_P = np.broadcast_to(world.shape, (K, Z, 3, 3)).copy()
        # the sample whose decision was in force at each recorded point
        owner = np.clip((np.arange(K) - 1) // record, 0, max(S - 1, 0))
        if K:  # mapped outputs are concatenated horizontally, one block per point
            ee = (
                np.array(sys_.ee_pose.map(K)(X[:, 2 * m :].T)).reshape(sys_.n_agents, K, 6).transpose(1, 0, 2)
            )
            centers, shapes, _ = sys_.bodies.map(K)(X.T)
            centers = np.array(centers).reshape(n_b, K, 3).transpose(1, 0, 2)
            shapes = np.array(shapes).reshape(n_b, 3, K, 3).transpose(2, 0, 1, 3)
            env = np.array([obstacle_env(c, P) for c, P in zip(obs_c, obs_P, strict=True)]).reshape(K, -1)
            g = np.array(cs.function.map(K)(X.T, env.T)).T
            det = np.array(sys_.manipulability.map(K)(X[:, 2 * m :].T)).T
            n_p = sum(sys_.link_counts)
            links = np.array(sys_.link_points.map(K)(X[:, 2 * m :].T)).reshape(n_p, K, 3).transpose(1, 0, 2)
            qdot = np.array(sys_.qdot.map(K)(X.T)).T
            residual = np.array(sys_.grasp_residual.map(K)(X.T)).T
        else:
            links = np.zeros((0, sum(sys_.link_counts), 3))
            ee, centers, shapes = (
                np.zeros((0, sys_.n_agents, 6)),
                np.zeros((0, n_b, 3)),
                np.zeros((0, n_b, 3, 3)),
            )
            g, det = np.zeros((0, len(cs.names))), np.zeros((0, sys_.n_agents))
            qdot, residual = np.zeros((0, sys_.nq)), np.zeros((0, 7 * sys_.n_agents))
        if S:
            lower = np.array([b[0] for b in self.state_bounds[:S]])[owner]
            upper = np.array([b[1] for b in self.state_bounds[:S]])[owner]
        else:
            lower, upper = np.tile(cs.lower, (K, 1)), np.tile(cs.upper, (K, 1))
        infos = [s[1] for s in self.samples[:S]]
        n_tau = 0 if ocp.torque_set is None else len(ocp.torque_set.names)
        arrays = {
            "t": t,
            "x": X,
            "object_pose": X[:, :m] @ sys_.S,
            "object_velocity": X[:, m : 2 * m] @ sys_.S,
            "q": X[:, 2 * m :],
            "ee_pose": ee,
            "link_points": links,
            "t_sample": np.array([s[0] for s in self.samples[:S]], float),
            "u": np.array([i.u for i in infos], float).reshape(-1, sys_.nu),
            "solve_time": np.array([i.solve_time for i in infos], float),
            "prep_time": np.array([i.prep_time for i in infos], float),
            "feedback_time": np.array([i.feedback_time for i in infos], float),
            "solver_status": np.array([i.status for i in infos], dtype=str),
            "fallback": np.array([i.fallback for i in infos], bool),
            "softened": np.array([i.softened for i in infos], bool),
            "slack": np.array([i.slack for i in infos], float),
            "reference_time": np.array([i.reference_time for i in infos], float),
            **{
                key: np.array([getattr(i, key) for i in infos], float).reshape(S, -1)
                if self.meta["estimated_parameters"] and S
                else np.zeros((S, len(self.meta["estimated_parameters"])))
                for key in ("estimate", "estimate_std")
            },
            "iterations": np.array([i.iterations for i in infos], int),
            "x_des": np.array(self.goal[:S], float).reshape(-1, sys_.nx),
            "x_measured": np.array([v[0] for v in self.plant_side[:S]], float).reshape(-1, sys_.nx),
            "u_applied": np.array([v[1] for v in self.plant_side[:S]], float).reshape(-1, sys_.nu),
            "disturbance": np.array([v[2] for v in self.plant_side[:S]], float).reshape(-1, 6),
            "u_lower": np.array([b[0] for b in self.u_bounds[:S]], float).reshape(-1, sys_.nu),
            "u_upper": np.array([b[1] for b in self.u_bounds[:S]], float).reshape(-1, sys_.nu),
            **{
                key: np.array([v[j] for v in self.torque[:S]], float).reshape(S if n_tau else 0, n_tau)
                if n_tau
                else np.zeros((S, 0))
                for j, key in enumerate(("torque", "torque_lower", "torque_upper"))
            },
            "body_center": centers,
            "body_shape": shapes,
            "obstacle_center": obs_c,
            "obstacle_shape": obs_P,
            "constraint": g,
            "constraint_lower": lower,
            "constraint_upper": upper,
            "det_JJt": det,
            "qdot": qdot,
            "grasp_residual": residual,
        }
        diagnosis = [
            {"t": t_k, "sample": k, "kind": "fallback" if i.fallback else "softened", **i.diagnosis}
            for k, (t_k, i) in enumerate(self.samples[:S])
            if i.diagnosis
        ]
        meta = {
            **self.meta,
            **({} if self.guide is None else {"guide": self.guide.summary()}),
            "diagnosis": diagnosis,
            "complete": complete,
            "status": status,
            "wall_time": wall,
            "samples_done": S,
        }
        return Result(arrays, meta)


def _checkpoint(rec: _Recorder, path: Path, wall0: float, failed_before: bool) -> bool:
    """Save a checkpoint; a failure (a full disk) is warned about once and the loop goes on."""
    try:
        rec.result(False, "running", time.perf_counter() - wall0).save(path)
    except OSError as e:
        if not failed_before:
            warnings.warn(f"checkpoint not written, the run goes on: {e}", RuntimeWarning, stacklevel=3)
        return True
    return False


def _solver_options_json(options: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v)) for k, v in options.items()
    }


def make_controller(
    problem: Problem, solver: str, solver_options: dict[str, Any] | None = None
) -> Controller:
    """The controller of a closed loop of ``problem`` with the back-end ``solver`` (its options
    the scenario's, updated by ``solver_options``): the OCP, the back-end, the load estimator if
    the scenario has one, the error margin and the brake, their functions compiled as the
    back-end's are (no guide: that needs the plan of the way)."""
    ocp = problem.ocp()
    options = problem.options_for(solver, solver_options)
    backend = make_backend(solver, ocp, options, problem.time_limit)
    estimator = None
    if problem.estimator is not None:  # its filter compiled as the back-end's functions are
        compiled = BackendOptions.model_validate(
            {k: options[k] for k in ("compile", "wait_for_compiler") if k in options}
        )
        estimator = LoadEstimator(ocp, problem.estimator, compiled.compile, compiled.wait_for_compiler)
    return Controller(ocp, backend, problem.error_margin, estimator, None, problem.check_stop)


def run_closed_loop(
    problem: Problem,
    solver: str | None = None,
    duration: float | None = None,
    out_dir: str | Path | None = None,
    progress: Callable[[Progress], None] | None = None,
    solver_options: dict[str, Any] | None = None,
    checkpoint_every: int = 100,
) -> Result:
    """Run the closed loop of a built problem; write ``out_dir/result.npz`` if out_dir is given.

    Never raises for a failed solve (the controller falls back) or an interruption
    (Ctrl-C, SIGTERM) of the loop: the result then holds the samples done,
    ``meta['complete']`` is False, ``meta['status']`` says why and ``meta['signal']`` names
    the signal. A signal during the build (before any sample) raises
    :class:`coopmpc.interrupts.Interrupted`: nothing was computed to keep.
    """
    with interrupts.interruptible():  # Ctrl-C and SIGTERM stop the build and the loop alike
        return _run(problem, solver, duration, out_dir, progress, solver_options, checkpoint_every)


def _run(
    problem: Problem,
    solver: str | None,
    duration: float | None,
    out_dir: str | Path | None,
    progress: Callable[[Progress], None] | None,
    solver_options: dict[str, Any] | None,
    checkpoint_every: int,
) -> Result:
    wall0 = time.perf_counter()
    system, h = problem.system, problem.config.h
    solver = solver or problem.solver
    duration = problem.duration if duration is None else duration
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    reference = context = None
    if problem.guide is not None:  # no way found: NoPathError, before anything is built or run
        context = GuideContext.of(problem, problem.guide)
        log.info("planning the guide's way to the goal (%s)", problem.guide.planner)
        reference = planned(context, problem.x0)
    controller = make_controller(problem, solver, solver_options)
    ocp, backend, estimator = controller.ocp, controller.backend, controller.estimator
    guide = None if reference is None else Guide(context, ocp, reference, paced=True)
    controller.guide = guide
    interrupts.check()  # a signal CasADi swallowed while building (an nlpsol's set-up) stops here
    truth = problem.plant
    plant = make_plant(truth, system, problem.situation.theta)
    s = problem.situation
    world = World(s.obstacle_center.copy(), s.obstacle_velocity.copy(), s.obstacle_shape.copy())
    steps = int(round(duration / h))
    body_names = system.body_names()
    meta = {
        "coopmpc_version": __version__,
        "name": problem.name,
        "scenario": problem.data,
        "solver": solver,
        "solver_options": _solver_options_json(backend.options),
        "h": h,
        "horizon": h * problem.config.intervals,
        "duration": duration,
        "record_per_sample": plant.record,
        "state_names": system.state_names,
        "input_names": system.input_names,
        "task": list(system.task),
        "q_layout": {a.name: a.chain.joint_names for a in system.agents},
        "body_names": body_names,
        "link_counts": system.link_counts,
        "body_kinds": ["agent"] * system.n_agents + ["object"],
        "obstacle_names": list(ocp.obstacle_names),
        "collision_pairs": [
            [pair_name(body_names, ocp.obstacle_names, pair), pair[1], pair[2], pair[3]]
            for pair in collision_pairs(system.n_agents, len(ocp.obstacle_names))
        ],
        "constraint_names": ocp.state_set.names,
        "constraint_kinds": ocp.state_set.kinds,
        "torque_names": [] if ocp.torque_set is None else ocp.torque_set.names,
        "u_des": ocp.u_hold.tolist(),
        "x_des": ocp.x_des.tolist(),
        "P": ocp.P.tolist(),
        "estimated_parameters": [] if estimator is None else estimator.names,
        # the plant's parameters the estimates are to be compared with (its wrench: 'disturbance')
        "true_parameters": [] if estimator is None else plant.theta[estimator.index].tolist(),
        "build_time": time.perf_counter() - wall0,
    }
    in_vm = compiling(backend)  # the compiler still runs: the first samples run in CasADi's VM
    if in_vm:
        log.info("the compiler runs in the background; CasADi's virtual machine solves until it is done")
    log.info("running %d samples of %g s (%g s simulated)", steps, h, duration)
    rec = _Recorder(problem, ocp, world, meta)
    rec.guide = guide
    x = problem.x0.copy()
    rec.t.append(0.0)
    rec.x.append(x)
    out_path = Path(out_dir) / "result.npz" if out_dir is not None else None
    status, complete = "running", False
    checkpoint_failed = False
    noise = np.random.default_rng(truth.noise_seed)
    pushes = np.random.default_rng(truth.disturbance_seed)
    # inputs decided but not yet applied (input delay): the start's holding wrench meanwhile
    pending = deque([system.holding_wrench(x, s.theta)] * truth.input_delay)
    warned = CasadiWarnings()
    try:
        with warned:
            for k in range(steps):
                t = warned.t = k * h
                if world.moving:  # what the robots perceive of the obstacles now
                    controller.set_obstacles(centers=world.centers(t))
                measured = x if truth.noise_std is None else x + noise.normal(0.0, truth.noise_std)
                info = controller.step(measured)
                interrupts.check()  # a solver may have swallowed the signal
                if in_vm and not compiling(backend):  # the background compiler has finished
                    in_vm = False
                    meta["compiled_from"] = t + h
                    log.info("compiled code in use from t = %g s (sample %d)", t + h, k + 1)
                pending.append(info.u)
                applied = pending.popleft()
                plant.theta[10:16] = truth.disturbance(t, pushes)
                rec.sample(t, x, info, measured, applied, plant.theta[10:16])
                ts, xs = plant.step(x, applied, t, h)
                rec.t.extend(ts)
                rec.x.extend(xs)
                x = xs[-1]
                interrupts.check()
                if progress is not None:
                    err = float(np.linalg.norm(x[: system.m] - ocp.x_des[: system.m]))
                    progress(Progress(k + 1, steps, t + h, info, err, controller))
                if out_path is not None and checkpoint_every and (k + 1) % checkpoint_every == 0:
                    checkpoint_failed = _checkpoint(rec, out_path, wall0, checkpoint_failed)
        status, complete = "complete", True
    except KeyboardInterrupt as e:  # ours, or one CasADi raised anew when it met ours inside a call
        status = "interrupted"
        signum = e.signum if isinstance(e, interrupts.Interrupted) else interrupts.received()
        if signum is not None:
            meta["signal"] = interrupts.Interrupted(signum).name
    except PlantStalled as e:  # say where: the constraints nearest their bounds when it stalled
        env = obstacle_env(world.centers(e.t), world.shape)
        nearest = ocp.current_state_set.nearest(ocp.current_state_set(e.x, env))
        status = f"failed: {e}; nearest constraints: " + ", ".join(
            f"{name} ({100 * margin:.2g} % of its bound)" for name, margin in nearest
        )
    except Exception as e:  # noqa: BLE001 - any failure must still leave a result
        status = f"failed: {type(e).__name__}: {e}"
    finally:
        if guide is not None:
            guide.close()
    if warned.kinds:
        meta["casadi_warnings"] = warned.record()
        print("\n".join(warned.summary()), file=sys.stderr)
    with interrupts.deferred():  # written whole, even when a signal arrives now
        result = rec.result(complete, status, time.perf_counter() - wall0)
        if out_path is not None:
            result.save(out_path)
    return result
