"""The build layer: from a scenario (data) to the model and problem it describes.

:func:`build` turns a :class:`~coopmpc.scenario.Scenario` into a :class:`Problem`: the
coupled :class:`~coopmpc.system.System` (the structure: team, grasps, bodies, task),
the OCP's structure (:class:`~coopmpc.ocp.OcpConfig`) and the numbers of the situation
(:class:`~coopmpc.ocp.Situation`: goal, weights, load, obstacles, bounds), the initial
state, and what the run needs. Joints given as ``auto`` are found by inverse
kinematics here, and the physics is checked (grasps consistent, start and goal clear
of the obstacles and inside the bounds). No module below this one reads the scenario.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from coopmpc import interrupts
from coopmpc.constraints import (
    ConstraintSet,
    Limits,
    obstacle_env,
    state_constraint_report,
    state_constraints,
)
from coopmpc.estimation import EstimatorSettings
from coopmpc.guide import GuideSettings
from coopmpc.object import Body, RigidObject
from coopmpc.ocp import OcpConfig, OptimalControlProblem, Situation
from coopmpc.robots import (
    MOUNT,
    Chain,
    Joint,
    Link,
    UrdfError,
    base_joints,
    resolve_urdf,
    urdf_joints,
    urdf_links,
)
from coopmpc.scenario import AgentSpec, Scenario, ScenarioError, Vec3, spd_matrix
from coopmpc.simulation import PlantModel
from coopmpc.solvers import SolverOptionsError, validate_options
from coopmpc.system import Agent, Grasp, System

GRASP_TOLERANCE = 1e-4

log = logging.getLogger(__name__)


@dataclass
class Problem:
    """Everything one closed loop needs, built once from a scenario.

    ``system`` and ``config`` are the structure (what is compiled); ``situation`` the
    numbers (changeable while running, see :class:`~coopmpc.ocp.OptimalControlProblem`);
    ``data`` the scenario as plain data with every ``auto`` and URDF path resolved, which
    a result records so that it is self-contained.
    """

    name: str
    system: System
    config: OcpConfig
    situation: Situation
    obstacle_names: list[str]
    x0: np.ndarray
    duration: float
    solver: str
    solver_options: dict[str, Any]
    time_limit: float | None
    data: dict[str, Any] = field(repr=False)
    plant: PlantModel = field(default_factory=PlantModel)
    error_margin: tuple[float, int, float] = (2.0, 50, 0.05)  # the controller's PredictionErrorMargin
    estimator: EstimatorSettings | None = None  # the controller's LoadEstimator (None: none)
    guide: GuideSettings | None = None  # the global guide (None: regulation to the goal)
    check_stop: bool = False  # the controller's check of a stop after each plan's first input

    def ocp(self) -> OptimalControlProblem:
        """A new optimal control problem of this problem (its own copy of the situation)."""
        return OptimalControlProblem(
            self.system, self.config, self.situation, self.obstacle_names, self.state_set
        )

    def options_for(self, solver: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
        """The options a back-end gets: the scenario's own solver options when ``solver`` is the
        scenario's solver (another back-end does not take them), then ``options`` over them."""
        own = self.solver_options if solver == self.solver else {}
        return {**own, **(options or {})}

    @cached_property
    def state_set(self) -> ConstraintSet:
        """The state constraints in the problem's situation (validation and audit)."""
        env = obstacle_env(self.situation.obstacle_center, self.situation.obstacle_shape)
        return state_constraints(
            self.system, self.obstacle_names, self.situation.limits, self.config.collision, env
        )

    @property
    def x_des(self) -> np.ndarray:
        """The desired state [x_O_des, 0, q_des]."""
        return self.situation.x_des


def _agent(spec: AgentSpec, gravity: Vec3) -> tuple[Agent, str | None]:
    """The agent and the file of its URDF (None for joints listed in the scenario)."""
    urdf = resolve_urdf(spec.arm.urdf, Path.cwd()) if spec.arm.urdf is not None else None
    if spec.base.mass is not None:
        base_link = Link(
            "base",
            spec.base.mass,
            (0.0, 0.0, 0.0),
            tuple(map(tuple, spd_matrix(spec.base.inertia, "inertia"))),
        )
    elif urdf is not None:
        root = urdf_links(urdf).get(spec.arm.root)
        if root is None:
            raise ScenarioError(f"agent '{spec.name}' arm.root '{spec.arm.root}' is not a link of {urdf}")
        base_link = Link("base", root.mass, root.com, root.inertia)
    else:
        raise ScenarioError(f"agent '{spec.name}' base.mass is null: that needs a URDF arm (arm.urdf)")
    joints = base_joints(list(spec.base.dofs), base_link)
    joints.append(
        Joint(MOUNT, "fixed", Link(MOUNT), origin_xyz=spec.base.mount.xyz, origin_rpy=spec.base.mount.rpy)
    )
    if urdf is None:
        for j in spec.arm.joints:
            joints.append(Joint(j.name, j.type, j.link.link(j.name), j.axis, j.origin.xyz, j.origin.rpy))
    else:
        joints += urdf_joints(urdf, spec.arm.root, spec.arm.tip)
    chain = Chain(tuple(joints), spec.arm.tool.xyz, spec.arm.tool.rpy, gravity)
    frame = spec.body.frame
    if frame not in chain.frame_names():
        raise ScenarioError(
            f"agent '{spec.name}' body.frame '{frame}' is not a frame of the agent; "
            f"choose one of {chain.frame_names()}"
        )
    resolution = spec.resolution if spec.resolution == "inertia" else tuple(spec.resolution)
    body = Body(frame, spec.body.center, tuple(map(tuple, spec.body.shape)))
    return Agent(spec.name, chain, body, resolution), (str(urdf) if urdf is not None else None)


def build_system(scenario: Scenario) -> tuple[System, list[str | None]]:
    """The :class:`System` of a scenario, and the URDF file of each agent (None for joint lists)."""
    obj = RigidObject(
        scenario.object.mass,
        tuple(map(tuple, spd_matrix(scenario.object.inertia, "inertia"))),
        Body("object", scenario.object.body.center, tuple(map(tuple, scenario.object.body.shape))),
        scenario.gravity,
        scenario.object.com,
    )
    built = []
    for i, a in enumerate(scenario.agents):
        try:
            built.append(_agent(a, scenario.gravity))
        except (UrdfError, FileNotFoundError) as e:
            raise ValueError(f"agents[{i}] ({a.name}).arm.urdf: {e}") from None
    grasps = [Grasp(a.grasp.xyz, a.grasp.euler) for a in scenario.agents]
    return System(obj, [b[0] for b in built], grasps, tuple(scenario.task)), [b[1] for b in built]


def _bound(scenario: Scenario, system: System, key: str, attribute: str, missing: float) -> np.ndarray:
    """Stacked bounds ``key`` of every agent, ``urdf`` entries read from the joints' ``attribute``."""
    out = []
    for spec, agent in zip(scenario.agents, system.agents, strict=True):
        for k, v in enumerate(getattr(spec.bounds, key)):
            if v == "urdf":
                joint = agent.chain.moving[k]
                v = getattr(joint, attribute)
                if v is None:
                    raise ScenarioError(
                        f"agent '{spec.name}' bounds.{key}[{k}] is 'urdf' but joint '{joint.name}' has "
                        "no such limit in a URDF: give a number"
                    )
            out.append(missing if v is None else float(v))
    return np.array(out)


def limits_of(scenario: Scenario, system: System) -> Limits:
    """The bounds of a scenario, URDF limits resolved."""
    return Limits(
        q_lower=_bound(scenario, system, "q_lower", "lower", -np.inf),
        q_upper=_bound(scenario, system, "q_upper", "upper", np.inf),
        qdot_max=_bound(scenario, system, "qdot_max", "velocity", np.inf),
        u_max=np.concatenate([np.asarray(a.bounds.u_max, float) for a in scenario.agents]),
        det_min=np.array([a.det_min for a in scenario.agents], float),
        theta_max=scenario.theta_max,
        backoff=scenario.controller.backoff,
    )


def _weights(value: float | list[float], size: int) -> np.ndarray:
    return np.full(size, float(value)) if np.isscalar(value) else np.asarray(value, float)


def _ik_seed(scenario: Scenario, system: System, limits: Limits, i: int, pose: np.ndarray) -> np.ndarray:
    """Where the inverse kinematics of ``q0: auto`` starts: the given seed, else the base at the
    end-effector's position and every other joint mid-range (0 if unbounded)."""
    spec = scenario.agents[i]
    if spec.q_seed is not None:
        return np.asarray(spec.q_seed, float)
    sl = system.q_slices[i]
    lo, hi = limits.q_lower[sl], limits.q_upper[sl]
    bounded = np.isfinite(lo) & np.isfinite(hi)
    seed = np.zeros(len(lo))
    seed[bounded] = 0.5 * (lo[bounded] + hi[bounded])
    p_O = (np.asarray(pose) @ system.S)[:3]
    for k, dof in enumerate(spec.base.dofs):
        if dof in ("x", "y", "z"):
            seed[k] = p_O["xyz".index(dof)]
    return seed


def _joints(scenario: Scenario, system: System, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """(q0, q_des): as given, or by inverse kinematics where ``auto``."""
    m = system.m
    q0, q_des = np.zeros(system.nq), np.zeros(system.nq)
    pose0 = np.asarray(scenario.object_pose0, float)
    pose_des = np.asarray(scenario.object_pose_des, float)
    for key, target, pose in (("q0", q0, pose0), ("q_des", q_des, pose_des)):
        auto = []
        for i, spec in enumerate(scenario.agents):
            value = getattr(spec, key)
            sl = system.q_slices[i]
            if value == "auto":
                auto.append(i)
                if key == "q0":
                    target[sl] = _ik_seed(scenario, system, limits, i, pose)
                else:  # the start's formation, moved with the object
                    target[sl] = q0[sl]
                    shift = ((pose_des - pose0) @ system.S)[:3]
                    for k, dof in enumerate(spec.base.dofs):
                        if dof in ("x", "y", "z"):
                            target[sl.start + k] += shift["xyz".index(dof)]
            else:
                target[sl] = value
        if auto:
            solved, _ = system.inverse_kinematics(pose, target)
            for i in auto:
                sl = system.q_slices[i]
                target[sl] = solved[sl]
                x = system.state(pose, np.zeros(m), target)
                r = np.array(system.grasp_residual(x)).reshape(system.n_agents, -1)[i]
                if np.linalg.norm(r) > 1e-9:
                    raise ScenarioError(
                        f"agents[{i}] ({scenario.agents[i].name}).{key}: 'auto' found no joints holding the "
                        f"object at {pose.tolist()} (grasp residual {np.linalg.norm(r):.2g}); give q_seed "
                        f"near a solution, or the joints themselves"
                    )
    return q0, q_des


def build(scenario: Scenario) -> Problem:
    """Build the problem a scenario describes; :class:`ScenarioError` names what is wrong."""
    ctrl = scenario.controller
    start = time.perf_counter()
    log.info("building %s: the model of %d agents and the object", scenario.name, len(scenario.agents))
    try:
        validate_options(ctrl.solver, ctrl.solver_options)
    except SolverOptionsError as e:
        raise ScenarioError(
            f"scenario {scenario.name} is invalid:\n  controller.solver_options: {e}"
        ) from None
    try:
        system, urdfs = build_system(scenario)
    except (ValueError, OSError) as e:
        raise ScenarioError(f"scenario {scenario.name} is invalid:\n  {e}") from None
    limits = limits_of(scenario, system)
    q0, q_des = _joints(scenario, system, limits)
    m = system.m
    v0 = scenario.object_velocity0 or [0.0] * m
    x0 = system.state(scenario.object_pose0, v0, q0)
    x_des = system.state(scenario.object_pose_des, np.zeros(m), q_des)
    w = ctrl.weights
    terminal = w.P if w.P in ("riccati", "Q") else "given"
    obstacles = scenario.obstacles
    situation = Situation(
        x_des=x_des,
        Q_diag=_weights(w.Q, system.nx),
        R_diag=_weights(w.R, system.nu),
        P_diag=_weights(w.P, system.nx) if terminal == "given" else None,
        theta=system.theta_nominal.copy(),
        limits=limits,
        gamma=ctrl.collision_decay or 0.0,
        obstacle_center=np.array([o.center for o in obstacles], float).reshape(-1, 3),
        obstacle_velocity=np.array([o.velocity for o in obstacles], float).reshape(-1, 3),
        obstacle_shape=np.array([o.shape for o in obstacles], float).reshape(-1, 3, 3),
        slack_weight=ctrl.slack_weight,
    )
    config = OcpConfig(
        h=ctrl.h,
        intervals=ctrl.intervals,
        rk_substeps=ctrl.rk_substeps,
        midpoints=ctrl.check_midpoints,
        input_set=ctrl.input_set,
        collision=ctrl.collision,
        barrier=ctrl.collision_decay is not None,
        terminal_weight=terminal,
        input_cost=w.input_cost,
        terminal_alpha=w.terminal_alpha,
        parametric=ctrl.parametric,
        soft=ctrl.soft_constraints,
    )
    data = scenario.model_dump(mode="json")
    for i, agent in enumerate(data["agents"]):
        sl = system.q_slices[i]
        agent["q0"], agent["q_des"] = q0[sl].tolist(), q_des[sl].tolist()
        if urdfs[i] is not None:
            agent["arm"]["urdf"] = urdfs[i]
    problem = Problem(
        name=scenario.name,
        system=system,
        config=config,
        situation=situation,
        obstacle_names=[o.name for o in obstacles],
        x0=x0,
        duration=ctrl.duration,
        solver=ctrl.solver,
        solver_options=dict(ctrl.solver_options),
        time_limit=ctrl.time_limit,
        data=data,
        plant=plant_model(scenario, system),
        error_margin=(ctrl.error_margin.factor, ctrl.error_margin.window, ctrl.error_margin.initial),
        estimator=_estimator_settings(scenario),
        guide=_guide_settings(scenario),
        check_stop=ctrl.check_stop,
    )
    check_physics(problem)
    interrupts.check()  # a signal CasADi swallowed in its symbolic work stops the build here
    log.info(
        "built %s in %.1f s: state %d, input %d, %d obstacles, %d state constraint rows",
        scenario.name,
        time.perf_counter() - start,
        system.nx,
        system.nu,
        len(obstacles),
        len(problem.state_set.names),
    )
    return problem


def _estimator_settings(scenario: Scenario) -> EstimatorSettings | None:
    spec = scenario.controller.estimator
    if spec is None:
        return None
    values = spec.model_dump()
    return EstimatorSettings(**{**values, "parameters": tuple(values["parameters"])})


def _plant_system(scenario: Scenario) -> System | None:
    """The coupled system with the plant's own agent masses and inertias (None: the model's)."""
    overrides: dict[str, object] = {}
    for i, agent in enumerate(scenario.agents):
        spec = scenario.plant.agents.get(agent.name)
        if spec is None:
            continue
        for key in ("mass", "inertia"):
            if getattr(spec.base, key) is not None:
                overrides[f"agents.{i}.base.{key}"] = getattr(spec.base, key)
        for j, joint in enumerate(agent.arm.joints or []):
            link = spec.links.get(joint.name)
            for key in ("mass", "inertia") if link is not None else ():
                if getattr(link, key) is not None:
                    overrides[f"agents.{i}.arm.joints.{j}.link.{key}"] = getattr(link, key)
    if not overrides:
        return None
    return build_system(scenario.with_changes(overrides))[0]


def _check_engine(scenario: Scenario, system: System) -> None:
    """A MuJoCo plant needs MuJoCo."""
    if scenario.plant.engine != "mujoco":
        return
    try:
        import mujoco  # noqa: F401
    except ImportError:
        raise ScenarioError(
            "plant.engine: mujoco needs MuJoCo, which is not installed: pip install 'coopmpc[mujoco]' "
            "(or use plant.engine: coopmpc)"
        ) from None


def _guide_settings(scenario: Scenario) -> GuideSettings | None:
    """The guide's settings; it plans with OMPL, an extra."""
    spec = scenario.controller.guide
    if spec is None:
        return None
    try:
        import ompl  # noqa: F401
    except ImportError:
        raise ScenarioError(
            "controller.guide plans with OMPL, which is not installed: pip install 'coopmpc[guide]' (or set "
            "controller.guide: null)"
        ) from None
    return GuideSettings(**spec.model_dump())


def plant_model(scenario: Scenario, system: System) -> PlantModel:
    """How the scenario's plant differs from the model (its ``plant`` section)."""
    _check_engine(scenario, system)
    spec = scenario.plant
    o = spec.object
    theta = None
    if (o.mass, o.inertia, o.com) != (None, None, None):
        obj = scenario.object
        true = RigidObject(
            o.mass if o.mass is not None else obj.mass,
            tuple(map(tuple, spd_matrix(o.inertia if o.inertia is not None else obj.inertia, "inertia"))),
            system.object.body,
            scenario.gravity,
            o.com if o.com is not None else obj.com,
        )
        theta = true.parameters()
    n = spec.measurement_noise
    std = None
    if (n.pose, n.velocity, n.joints) != (0.0, 0.0, 0.0):
        m = system.m
        std = np.concatenate([np.full(m, n.pose), np.full(m, n.velocity), np.full(system.nq, n.joints)])
    d = spec.disturbance
    return PlantModel(
        system=_plant_system(scenario),
        theta=theta,
        engine=spec.engine,
        mujoco=spec.mujoco.model_dump(),
        noise_std=std,
        noise_seed=n.seed,
        input_delay=spec.input_delay,
        wrench=np.asarray(d.wrench, float),
        disturbance_start=d.start,
        disturbance_sigma=d.sigma,
        disturbance_seed=d.seed,
    )


def check_physics(problem: Problem) -> None:
    """Reject states inconsistent with the grasps, in an obstacle, or at a singularity or bound."""
    system = problem.system
    problems = []
    names = [a.name for a in system.agents]
    for label, key, x in (("initial", "q0", problem.x0), ("desired", "q_des", problem.x_des)):
        r = np.array(system.grasp_residual(x)).reshape(system.n_agents, -1)
        for i, name in enumerate(names):
            err = float(np.linalg.norm(r[i]))
            if err > GRASP_TOLERANCE:
                q_fix, res = system.inverse_kinematics(x[: system.m], x[2 * system.m :])
                hint = (
                    f"; joints consistent with the object pose would be "
                    f"{np.round(q_fix[system.q_slices[i]], 6).tolist()} (or write {key}: auto)"
                    if res < 1e-9
                    else f" (or write {key}: auto)"
                )
                problems.append(
                    f"agents[{i}] ({name}).{key}: the {label} state is not consistent with the grasp: "
                    f"residual {err:.3g} (tolerance {GRASP_TOLERANCE}){hint}"
                )
        for msg in state_constraint_report(problem.state_set, x):
            problems.append(f"{label} state: {msg}")
    if problems:
        raise ScenarioError(f"scenario {problem.name} is invalid:\n  " + "\n  ".join(problems))
