"""Scenario files: schema, validation and the built-in scenarios. Data only.

A scenario is data (YAML): agents, object, grasps, obstacles, initial and desired
states, bounds, weights, horizon and sampling period. :func:`load_scenario` reads a
built-in scenario by name or a file by path and validates its schema; every rejection
names the field and what is wrong. :func:`coopmpc.build.build` turns a scenario into
the model and problem (and checks its physics). See ``docs/scenarios.md`` for the format.
"""

from __future__ import annotations

import copy
import difflib
import typing
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import casadi as ca
import numpy as np
import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from coopmpc.geometry import ellipsoid_shape, euler_to_rotation
from coopmpc.robots import Link
from coopmpc.system import selection_matrix


class ScenarioError(ValueError):
    """A scenario was rejected; the message names the field and the fix."""


#: Largest magnitude of a coordinate, a length or a mass in a scenario (m, kg): beyond it a value
#: is a typo, and the model's arithmetic would lose all precision.
LARGEST = 1e6
#: The largest teams and scenes validated (a larger one is refused, not left to build for minutes).
MAX_AGENTS = 16
MAX_OBSTACLES = 100
MAX_JOINTS = 40


def _three(v: Any) -> Any:
    """A 3-vector: exactly three finite numbers, each of magnitude at most LARGEST."""
    if isinstance(v, (list, tuple)):
        if len(v) != 3:
            raise ValueError(f"needs 3 numbers [x, y, z], got {len(v)}")
        for x in v:
            if isinstance(x, (int, float)) and not isinstance(x, bool) and abs(x) > LARGEST:
                raise ValueError(f"{x:g} is beyond {LARGEST:g} in magnitude")
    return v


Vec3 = Annotated[tuple[float, float, float], BeforeValidator(_three)]


def spd_matrix(matrix: Any, field: str, allow_psd: bool = False) -> np.ndarray:
    """Accept a 3x3 matrix or a 3-vector diagonal; check symmetric positive (semi)definite."""
    A = np.array(matrix, dtype=float)
    if A.shape == (3,):
        A = np.diag(A)
    if A.shape != (3, 3):
        raise ValueError(f"{field} must be a 3x3 matrix or a 3-vector diagonal, got shape {A.shape}")
    if not np.allclose(A, A.T, atol=1e-12):
        raise ValueError(f"{field} is not symmetric: {A.tolist()}")
    lo = np.linalg.eigvalsh(A)[0]
    if lo < 0 or (lo == 0 and not allow_psd):
        kind = "positive semidefinite" if allow_psd else "positive definite"
        raise ValueError(f"{field} is not {kind} (smallest eigenvalue {lo:.3g})")
    return A


def _check_spd_inertia(v: Any) -> Any:
    spd_matrix(v, "inertia")
    return v


SpdInertia = Annotated[list[list[float]] | Vec3, AfterValidator(_check_spd_inertia)]


class Strict(BaseModel):
    """Base model: unknown fields are errors (a typo must not be silently ignored), and every
    number must be finite (NaN and infinity are rejected)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Inertial(Strict):
    """Mass, centre of mass and inertia about it (3x3 or diagonal), in the link frame."""

    mass: float = Field(ge=0, le=LARGEST)
    com: Vec3 = (0.0, 0.0, 0.0)
    inertia: list[list[float]] | Vec3 = (0.0, 0.0, 0.0)

    @field_validator("inertia")
    @classmethod
    def _inertia_psd(cls, v: Any) -> Any:
        spd_matrix(v, "inertia", allow_psd=True)
        return v

    def link(self, name: str) -> Link:
        """As a :class:`Link`."""
        return Link(name, self.mass, self.com, tuple(map(tuple, spd_matrix(self.inertia, "inertia", True))))


class Origin(Strict):
    """A fixed transform: translation and URDF roll-pitch-yaw."""

    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)


class GraspSpec(Strict):
    """Pose of the end-effector in the object frame: position and x-y-z Euler angles."""

    xyz: Vec3
    euler: Vec3 = (0.0, 0.0, 0.0)


class JointSpec(Strict):
    """One arm joint and the link it moves."""

    name: str
    type: Literal["revolute", "prismatic", "fixed"]
    axis: Vec3 = (0.0, 0.0, 1.0)
    origin: Origin = Origin()
    link: Inertial = Inertial(mass=0.0)

    @field_validator("axis")
    @classmethod
    def _unit_axis(cls, v: Vec3) -> Vec3:
        if np.linalg.norm(v) < 1e-9:
            raise ValueError("axis must be a nonzero 3-vector")
        return v


class ArmSpec(Strict):
    """A serial arm: joints listed here, or a URDF chain from ``root`` to ``tip``."""

    joints: list[JointSpec] | None = Field(None, max_length=MAX_JOINTS)
    urdf: str | None = None
    root: str | None = None
    tip: str | None = None
    tool: Origin = Origin()

    @model_validator(mode="after")
    def _one_source(self) -> ArmSpec:
        if (self.joints is None) == (self.urdf is None):
            raise ValueError("give either 'joints' or 'urdf' (with 'root' and 'tip'), not both or neither")
        if self.urdf is not None and (self.root is None or self.tip is None):
            raise ValueError("a URDF arm needs 'root' and 'tip' link names")
        return self


class BaseSpec(Strict):
    """The moving base: its coordinates (subset of x, y, z, phi, theta, psi) and body.

    With a URDF arm, ``mass: null`` takes the base's mass, centre of mass and inertia
    from the URDF's root link.
    """

    dofs: list[Literal["x", "y", "z", "phi", "theta", "psi"]]
    mass: float | None = Field(gt=0, le=LARGEST)
    inertia: SpdInertia = (1.0, 1.0, 1.0)
    mount: Origin = Origin()


class EllipsoidSpec(Strict):
    """An ellipsoid: centre, semi-axes, and x-y-z Euler angles of its principal axes."""

    center: Vec3 = (0.0, 0.0, 0.0)
    semi_axes: Vec3
    euler: Vec3 = (0.0, 0.0, 0.0)

    @field_validator("semi_axes")
    @classmethod
    def _positive(cls, v: Vec3) -> Vec3:
        if min(v) <= 0:
            raise ValueError(f"semi_axes must be positive, got {list(v)}")
        if max(v) / min(v) > 1e6:
            raise ValueError(f"semi_axes {list(v)} differ by more than 1e6: give the body a finite thickness")
        return v

    @property
    def shape(self) -> np.ndarray:
        """The shape matrix P."""
        return ellipsoid_shape(self.semi_axes, np.array(euler_to_rotation(ca.DM(self.euler))))


class BodySpec(EllipsoidSpec):
    """A bounding ellipsoid attached to a frame of the agent (``base``, a link name, or ``ee``)."""

    frame: str = "base"


class ObstacleSpec(EllipsoidSpec):
    """An ellipsoidal obstacle O_z; ``velocity`` moves its centre at a constant rate [m/s]."""

    name: str
    velocity: Vec3 = (0.0, 0.0, 0.0)


FromUrdf = Literal["urdf"]


class Bounds(Strict):
    """Joint bounds (None: unbounded), joint speed bounds and the input bound of one agent.

    An entry ``urdf`` takes the joint's limit from the URDF of a URDF arm.
    """

    q_lower: list[float | None | FromUrdf] = Field(max_length=MAX_JOINTS)
    q_upper: list[float | None | FromUrdf] = Field(max_length=MAX_JOINTS)
    qdot_max: list[float | FromUrdf] = Field(max_length=MAX_JOINTS)
    u_max: list[float] = Field(max_length=6)

    @field_validator("qdot_max", "u_max")
    @classmethod
    def _positive_bounds(cls, v: list) -> list:
        bad = [x for x in v if x != "urdf" and not 0 < x <= LARGEST]
        if bad:
            raise ValueError(f"every entry must be positive (and at most {LARGEST:g}), got {bad}")
        return v

    @model_validator(mode="after")
    def _ordered(self) -> Bounds:
        for k, (lo, hi) in enumerate(zip(self.q_lower, self.q_upper, strict=False)):
            if isinstance(lo, float) and isinstance(hi, float) and lo >= hi:
                raise ValueError(f"q_lower[{k}] = {lo:g} is not below q_upper[{k}] = {hi:g}")
        return self


class AgentSpec(Strict):
    """One agent: base, arm, bounding body, grasp, states and bounds."""

    name: str
    base: BaseSpec
    arm: ArmSpec
    body: BodySpec
    grasp: GraspSpec
    q0: list[float] | Literal["auto"] = Field(
        description="initial joints, or 'auto': inverse kinematics from the grasp and object_pose0"
    )
    q_des: list[float] | Literal["auto"] = Field(
        description="desired joints, or 'auto': inverse kinematics from the grasp and object_pose_des, "
        "seeded by the start's formation moved with the object"
    )
    q_seed: list[float] | None = Field(
        None, description="where the inverse kinematics of q0: auto starts (default: arms mid-range)"
    )
    bounds: Bounds
    det_min: float = Field(gt=0, le=LARGEST, description="epsilon of |det(J J^T)| >= epsilon")
    resolution: Literal["inertia"] | list[float] = Field(
        "inertia",
        description="redundancy resolution of an agent with more joints than task coordinates: "
        "'inertia' (the paper's dynamically consistent inverse) or one positive weight per joint "
        "(joints with smaller weights move more)",
    )

    @field_validator("resolution")
    @classmethod
    def _positive_weights(cls, v: Any) -> Any:
        if v != "inertia" and min(v) <= 0:
            raise ValueError(f"resolution weights must be positive, got {v}")
        return v


class ObjectSpec(Strict):
    """The grasped object: mass, inertia about its centre of mass, the centre of mass in the
    object frame (default at its origin, as in the paper) and its bounding ellipsoid."""

    mass: float = Field(gt=0, le=LARGEST)
    inertia: SpdInertia
    com: Vec3 = (0.0, 0.0, 0.0)
    body: EllipsoidSpec


class Weights(Strict):
    """Cost weights: a scalar (times identity) or a diagonal list."""

    Q: float | list[float] = Field(description="state weights, >= 0")
    R: float | list[float] = Field(description="input weights, > 0")
    P: Literal["riccati", "Q"] | float | list[float] = "riccati"
    input_cost: Literal["offset", "absolute"] = Field(
        "offset", description="offset: (u - u_des)^T R (u - u_des); absolute: the paper's u^T R u"
    )
    terminal_alpha: float | None = Field(None, gt=0, description="terminal set e^T P e <= alpha")

    @model_validator(mode="after")
    def _signs(self) -> Weights:
        for key, lowest, strict in (("Q", 0.0, False), ("R", 0.0, True), ("P", 0.0, False)):
            v = getattr(self, key)
            if isinstance(v, str):
                continue
            values = v if isinstance(v, list) else [v]
            bad = [x for x in values if (x <= lowest if strict else x < lowest) or x > LARGEST]
            if bad:
                need = "positive" if strict else "non-negative"
                raise ValueError(f"{key}: weights must be {need} (and at most {LARGEST:g}), got {bad[:5]}")
        return self


MAX_INTERVALS = 1000  # shooting intervals of one horizon
MAX_SAMPLES = 10_000_000  # samples of one closed loop


class ErrorMarginSpec(Strict):
    """Tightening of the state constraints by the model's observed one-step prediction error:
    ``factor`` times its largest value over the last ``window`` samples (factor 0: off), and
    ``initial`` of every bound's size at the first sample, before any error is seen."""

    factor: float = Field(2.0, ge=0, le=100)
    window: int = Field(50, ge=1, le=100_000)
    initial: float = Field(
        0.05, ge=0, le=0.25, description="before any error is seen: a share of every bound"
    )


class EstimatorSpec(Strict):
    """The load estimator (an extended Kalman filter on the object's parameters, see
    :mod:`coopmpc.estimation`): what it estimates and how uncertain that is a priori."""

    parameters: list[Literal["mass", "com", "wrench"]] = Field(
        ["mass", "wrench"], min_length=1, description="mass, com (centre of mass), wrench (external)"
    )
    mass_std: float = Field(0.5, gt=0, le=10, description="initial std, relative to the nominal mass")
    com_std: float = Field(0.1, gt=0, le=100, description="initial std of the centre of mass [m]")
    wrench_std: float = Field(0.1, gt=0, le=100, description="initial std, relative to the weight")
    mass_walk: float = Field(0.01, ge=0, le=10, description="random walk, relative mass per sqrt(s)")
    com_walk: float = Field(0.001, ge=0, le=100, description="random walk [m per sqrt(s)]")
    wrench_walk: float = Field(0.02, ge=0, le=100, description="random walk, weights per sqrt(s)")
    measurement_noise: float = Field(1e-3, gt=0, le=1e3, description="assumed std of every measured state")
    model_noise: float = Field(1e-5, ge=0, le=1e3, description="floor for what no parameter explains")

    @model_validator(mode="after")
    def _unique(self) -> EstimatorSpec:
        if len(set(self.parameters)) != len(self.parameters):
            raise ValueError(f"parameters {self.parameters} name one more than once")
        return self


class GuideSpec(Strict):
    """The global guide (docs/guide.md): a planned, optimised reference the NMPC tracks."""

    planner: Literal["rrtconnect", "rrtstar", "informedrrtstar", "prmstar", "bitstar"] = Field(
        "rrtconnect", description="OMPL's geometric planner"
    )
    time_limit: float = Field(5.0, gt=0, le=3600, description="planning time [s]")
    resolution: float = Field(0.05, gt=0, le=10, description="distance between collision checks [m]")
    replan_after: float = Field(
        5.0, ge=0, le=1e4, description="simulated time without progress before replanning [s]; 0: never"
    )
    inflation: float = Field(1.1, ge=1, le=3, description="factor the ellipsoids are grown by for the path")
    speed: float | None = Field(
        None, gt=0, le=100, description="object speed along the path [m/s]; null: half the slowest base"
    )
    interval: float = Field(0.5, gt=0, le=10, description="the reference's interval [s]")
    deviation: float = Field(1.0, gt=0, le=1e3, description="distance from the reference that replans [m]")
    seed: int = Field(0, ge=0, description="seed of the planner's random numbers")
    optimise_time_limit: float = Field(
        120.0, gt=0, le=36000, description="IPOPT's time for the reference [s]; then the kinematic one"
    )


class ControllerSpec(Strict):
    """Sampled-data NMPC settings."""

    h: float = Field(ge=1e-4, le=100, description="sampling period [s]")
    horizon: float = Field(gt=0, description="prediction horizon T_p [s]")
    duration: float = Field(gt=0, description="closed-loop simulated time [s]")
    weights: Weights
    rk_substeps: int = Field(2, ge=1, le=50)
    check_midpoints: bool = Field(
        True,
        description="check the speed bounds in the middle of every RK4 substep as well (the cubic "
        "Hermite interpolant of its ends), where a speed that turns between two substep ends peaks "
        "unseen; false checks the substep ends only (an rti step 0.8-0.9 times as long)",
    )
    check_stop: bool = Field(
        False,
        description="apply a plan's first input only if the state it leads to still has a braking stop "
        "that keeps every bound (on the model); otherwise brake now, so that a later failed or "
        "time-limited solve finds a stop",
    )
    input_set: Literal["box", "torque"] = "box"
    solver: str = "ipopt"
    solver_options: dict[str, Any] = {}
    time_limit: float | None = Field(None, gt=0, description="wall-time limit per solve [s]")
    backoff: float = Field(
        0.0,
        ge=0,
        lt=0.5,
        description="the OCP tightens every state bound by backoff * |bound| (backoff for a zero bound)",
    )
    collision: Literal["exact", "conservative"] = Field(
        "exact",
        description="collision rows: exact (Perram-Wertheim contact function at its maximiser) or "
        "conservative (the Minkowski outer bound, cheaper)",
    )
    collision_decay: float | None = Field(
        None, gt=0, le=1, description="gamma of the barrier h(x_{k+1}) >= (1 - gamma) h(x_k); null: h >= 0"
    )
    parametric: bool = Field(
        True,
        description="the situation (goal, obstacles, load, weights) as runtime parameters of the generated "
        "code; false compiles it in as constants (one compile per situation)",
    )
    soft_constraints: bool = Field(
        True,
        description="slack variables with an exact l1 penalty on the state constraints (the OCP stays "
        "solvable when the plant leaves the prediction); false: hard state constraints only",
    )
    slack_weight: float = Field(
        1e5, gt=0, le=1e8, description="penalty per unit of violation relative to the bound"
    )
    error_margin: ErrorMarginSpec = Field(default_factory=lambda: ErrorMarginSpec())
    estimator: EstimatorSpec | None = Field(
        None,
        description="estimate the object's load online and give it to the OCP at every sample "
        "(offset-free under a wrong mass or a push); null: the model's nominal load",
    )

    guide: GuideSpec | None = Field(
        None,
        description="plan a way round the obstacles before the run and track it (docs/guide.md); "
        "null: the paper's regulation to the goal",
    )

    @model_validator(mode="after")
    def _estimator_parametric(self) -> ControllerSpec:
        for name in ("estimator", "guide"):
            if getattr(self, name) is not None and not self.parametric:
                raise ValueError(f"{name}: it changes the OCP at every sample, which needs parametric: true")
        return self

    @model_validator(mode="after")
    def _horizon_multiple(self) -> ControllerSpec:
        n = self.horizon / self.h
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError(f"horizon {self.horizon} must be a positive multiple of h = {self.h}")
        if round(n) > MAX_INTERVALS:
            raise ValueError(f"horizon {self.horizon} is {round(n)} intervals of h; at most {MAX_INTERVALS}")
        if self.duration / self.h > MAX_SAMPLES:
            raise ValueError(f"duration {self.duration} is more than {MAX_SAMPLES} samples of h = {self.h}")
        return self

    @property
    def intervals(self) -> int:
        """Shooting intervals N = T_p / h."""
        return int(round(self.horizon / self.h))


class PlantObjectSpec(Strict):
    """The object as it really is, where it differs from the model (``null``: as modelled)."""

    mass: float | None = Field(None, gt=0, le=LARGEST)
    inertia: SpdInertia | None = None
    com: Vec3 | None = None


class NoiseSpec(Strict):
    """Standard deviations of the measured state's noise (Gaussian, seeded): object pose
    (m, rad), object velocity (m/s, rad/s), joints (m or rad)."""

    pose: float = Field(0.0, ge=0, le=LARGEST)
    velocity: float = Field(0.0, ge=0, le=LARGEST)
    joints: float = Field(0.0, ge=0, le=LARGEST)
    seed: int = 0


class DisturbanceSpec(Strict):
    """An external wrench on the object (world axes, moment about the object frame's origin):
    ``wrench`` from time ``start`` on, plus, if ``sigma`` > 0, a seeded Gaussian wrench of that
    standard deviation per entry, drawn anew at every sample."""

    wrench: tuple[float, float, float, float, float, float] = (0.0,) * 6
    start: float = Field(0.0, ge=0)
    sigma: float = Field(0.0, ge=0, le=LARGEST)
    seed: int = 0


class PlantInertialSpec(Strict):
    """A body's mass and inertia (3x3 or diagonal, about its centre of mass) as they really are
    (``null``: as modelled)."""

    mass: float | None = Field(None, gt=0, le=LARGEST)
    inertia: list[list[float]] | Vec3 | None = None

    @field_validator("inertia")
    @classmethod
    def _inertia_psd(cls, v: Any) -> Any:
        if v is not None:
            spd_matrix(v, "inertia", allow_psd=True)
        return v


class PlantAgentSpec(Strict):
    """One agent as it really is: its base, and the links of its arm by the name of the joint
    that moves them (joint-list arms)."""

    base: PlantInertialSpec = PlantInertialSpec()
    links: dict[str, PlantInertialSpec] = Field({}, max_length=MAX_JOINTS)


class MujocoSpec(Strict):
    """Settings of the MuJoCo plant (``plant.engine: mujoco``)."""

    timestep: float = Field(
        1e-4, gt=0, le=2.5e-4, description="MuJoCo's step [s] (above 2.5e-4 it softens the welds)"
    )
    integrator: Literal["RK4", "Euler"] = "RK4"
    contacts: bool = Field(False, description="the bodies' ellipsoids collide (with the floor, if any)")
    floor: bool = Field(False, description="a floor plane at z = 0 (a collider only with contacts)")


class PlantSpec(Strict):
    """How the simulated plant differs from the controller's model (default: it does not)."""

    engine: Literal["coopmpc", "mujoco"] = Field(
        "coopmpc",
        description="coopmpc: the model's own closed-chain dynamics, integrated by SciPy; mujoco: the "
        "MuJoCo physics engine on a model generated from the scenario (the mujoco extra)",
    )
    mujoco: MujocoSpec = MujocoSpec()
    object: PlantObjectSpec = PlantObjectSpec()
    agents: dict[str, PlantAgentSpec] = Field({}, max_length=MAX_AGENTS)
    measurement_noise: NoiseSpec = NoiseSpec()
    input_delay: int = Field(0, ge=0, le=100, description="samples between a decision and its application")
    disturbance: DisturbanceSpec = DisturbanceSpec()


class Scenario(Strict):
    """A complete scenario file."""

    name: str
    description: str = ""
    notes: str = ""
    gravity: Vec3 = (0.0, 0.0, -9.81)

    @field_validator("gravity")
    @classmethod
    def _earthly(cls, v: Vec3) -> Vec3:
        if np.linalg.norm(v) > 1000:
            raise ValueError(f"gravity {list(v)} is above 1000 m/s^2 in magnitude: give it in m/s^2")
        return v

    task: list[str]
    theta_max: float = Field(1.3, gt=0, lt=np.pi / 2, description="theta-bar of Problem 1")
    object: ObjectSpec
    agents: list[AgentSpec] = Field(min_length=1, max_length=MAX_AGENTS)
    obstacles: list[ObstacleSpec] = Field([], max_length=MAX_OBSTACLES)
    object_pose0: list[float]
    object_velocity0: list[float] | None = None
    object_pose_des: list[float]
    controller: ControllerSpec
    plant: PlantSpec = PlantSpec()

    @model_validator(mode="after")
    def _dimensions(self) -> Scenario:
        try:
            selection_matrix(tuple(self.task))
        except ValueError as e:
            raise ValueError(f"task: {e}") from None
        m = len(self.task)
        for name in ("object_pose0", "object_pose_des", "object_velocity0"):
            v = getattr(self, name)
            if v is not None and len(v) != m:
                raise ValueError(f"{name} has {len(v)} entries; the task {self.task} has {m}")
        names = [a.name for a in self.agents]
        for label, group in (("agents", names), ("obstacles", [o.name for o in self.obstacles])):
            dup = sorted({n for n in group if group.count(n) > 1})
            if dup:
                raise ValueError(f"{label}: the names {dup} are used more than once; give each a unique name")
        if self.controller.guide is not None and not {"x", "y"} <= set(self.task):
            raise ValueError(
                f"controller.guide plans the object's position in the plane: the task {self.task} needs x "
                "and y; set controller.guide: null"
            )
        nu = m * len(self.agents)
        w = self.controller.weights
        for key, size in (("Q", 2 * m + self.nq), ("R", nu), ("P", 2 * m + self.nq)):
            v = getattr(w, key)
            if isinstance(v, list) and len(v) != size:
                raise ValueError(f"controller.weights.{key} has {len(v)} entries; it needs {size}")
        for i, a in enumerate(self.agents):
            n = (
                len(a.base.dofs) + sum(j.type != "fixed" for j in a.arm.joints or [])
                if a.arm.joints
                else None
            )
            where = f"agents[{i}] ({a.name})"
            if n is not None and n < m:
                raise ValueError(
                    f"{where}: {n} joint coordinates but {m} task coordinates; an agent needs at least as "
                    "many joints as task coordinates"
                )
            given = [v for v in (a.q0, a.q_des, a.q_seed) if isinstance(v, list)]
            nq = n if n is not None else (len(given[0]) if given else len(a.bounds.qdot_max))
            if a.resolution != "inertia" and len(a.resolution) != nq:
                raise ValueError(f"{where}.resolution has {len(a.resolution)} weights; it needs {nq}")
            for key in ("q0", "q_des", "q_seed"):
                v = getattr(a, key)
                if isinstance(v, list) and len(v) != nq:
                    raise ValueError(f"{where}.{key} has {len(v)} entries; it needs {nq}")
            for key, size in (("q_lower", nq), ("q_upper", nq), ("qdot_max", nq), ("u_max", m)):
                if len(getattr(a.bounds, key)) != size:
                    raise ValueError(
                        f"{where}.bounds.{key} has {len(getattr(a.bounds, key))}; it needs {size}"
                    )
        by_name = {a.name: a for a in self.agents}
        for name, spec in self.plant.agents.items():
            if name not in by_name:
                raise ValueError(f"plant.agents.{name}: no such agent; the agents are {names}")
            joints = by_name[name].arm.joints
            if spec.links and joints is None:
                raise ValueError(
                    f"plant.agents.{name}.links: the agent's arm comes from a URDF; give the plant's links "
                    "for joint-list arms only (or a URDF of the real robot as the model)"
                )
            unknown = [j for j in spec.links if j not in [jt.name for jt in joints or []]]
            if unknown:
                raise ValueError(
                    f"plant.agents.{name}.links: {unknown} are not joints of its arm "
                    f"({[jt.name for jt in joints or []]})"
                )
        return self

    @property
    def nq(self) -> int:
        """Total number of joint coordinates."""
        return sum(len(a.bounds.qdot_max) for a in self.agents)

    def with_changes(self, changes: dict[str, Any]) -> Scenario:
        """A copy with some fields replaced, validated again.

        Keys are dotted field paths, list entries by index: ``{"obstacles.0.center": [5, 4, 1],
        "object.mass": 0.5, "controller.horizon": 0.5}``. A path that does not exist is
        rejected (:class:`ScenarioError` naming it).
        """
        data = self.model_dump(mode="json")
        for path, value in changes.items():
            set_field(data, path, value)
        return parse_scenario(data, f"{self.name} with changes {sorted(changes)}")

    def requires(self) -> list[str]:
        """What this scenario needs beyond the default install (``robots``: URDF robot models)."""
        urdfs = [a.arm.urdf for a in self.agents if a.arm.urdf]
        return ["robots"] if any(u.startswith("package://") for u in urdfs) else []


def set_field(data: dict, path: str, value: Any) -> None:
    """Set ``data`` at a dotted path (``obstacles.0.center``), the containers along it existing."""
    keys = path.split(".")
    node: Any = data
    for depth, key in enumerate(keys):
        where = ".".join(keys[: depth + 1])
        last = depth == len(keys) - 1
        if isinstance(node, list):
            if not key.lstrip("-").isdigit() or not -len(node) <= int(key) < len(node):
                raise ScenarioError(
                    f"change {path!r}: {where} is not an index of a list of {len(node)} entries"
                )
            key = int(key)
        elif isinstance(node, dict):
            if key not in node and not last:
                raise ScenarioError(f"change {path!r}: {where} is not a field")
        else:
            raise ScenarioError(
                f"change {path!r}: {'.'.join(keys[:depth])} is a value, not a field with parts"
            )
        if last:
            node[key] = copy.deepcopy(value)
        else:
            node = node[key]


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with coopmpc."""
    files = resources.files("coopmpc") / "scenarios"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".yaml"))


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The schema model that holds the field at ``loc`` (list indices skipped), if any."""
    model: type[BaseModel] | None = Scenario
    for part in loc:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return None
        model = _first_model(field.annotation)
    return model


def _first_model(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _first_model(arg)
        if found is not None:
            return found
    return None


def _format_validation(e: ValidationError, source: str) -> str:
    lines = [f"scenario {source} is invalid:"]
    unknown: dict[tuple[str, ...], list[str]] = {}  # fields of a model -> unknown names, no close match
    for err in e.errors():
        loc = ".".join(str(p) if not isinstance(p, int) else f"[{p}]" for p in err["loc"]).replace(".[", "[")
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            parent = _model_at(err["loc"][:-1])
            fields = list(parent.model_fields) if parent else []
            close = difflib.get_close_matches(str(err["loc"][-1]), fields, n=1)
            if not close:
                unknown.setdefault(tuple(fields), []).append(loc)
                continue
            msg = f"not a field; did you mean '{close[0]}'?"
        elif err["type"] == "finite_number":
            msg = "must be a finite number (not NaN or infinity)"
        lines.append(f"  {loc}: {msg}" if loc else f"  {msg}")
    for fields, locs in unknown.items():
        names = ", ".join(locs[:5]) + (f" and {len(locs) - 5} more" if len(locs) > 5 else "")
        lines.append(f"  {names}: not fields here (the fields are {', '.join(fields)})")
    return "\n".join(lines)


def _absolute_urdf_paths(data: dict, base_dir: Path) -> dict:
    """The data with relative URDF paths made absolute (from the file's folder): a scenario
    recorded in a result then loads from any working directory. ``package://`` paths stay."""
    agents = data.get("agents")
    if not isinstance(agents, list):
        return data
    data = dict(data, agents=[copy.copy(a) for a in agents])
    for agent in data["agents"]:
        arm = agent.get("arm") if isinstance(agent, dict) else None
        urdf = arm.get("urdf") if isinstance(arm, dict) else None
        if isinstance(urdf, str) and not urdf.startswith("package://") and not Path(urdf).is_absolute():
            agent["arm"] = dict(arm, urdf=str((base_dir / urdf).resolve()))
    return data


def parse_scenario(data: dict, source: str = "<dict>", base_dir: Path | None = None) -> Scenario:
    """Validate scenario data (its schema) and return the :class:`Scenario`.

    Relative URDF paths are taken from ``base_dir`` (default: the working directory) and
    stored absolute. The physics (grasps, start and goal clear of the obstacles and within
    the bounds) is checked when the scenario is built (:func:`coopmpc.build.build`).
    """
    if isinstance(data, dict):
        data = _absolute_urdf_paths(data, base_dir or Path.cwd())
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(_format_validation(e, source)) from None


def _builtin_file(name: str):
    ref = resources.files("coopmpc") / "scenarios" / f"{name}.yaml"
    if not ref.is_file():
        raise ScenarioError(
            f"no built-in scenario '{name}'; built-in ones are {builtin_scenarios()}, "
            "or give the path of a .yaml file"
        )
    return ref


def builtin_text(name: str) -> str:
    """The YAML text of a built-in scenario (to start a file of one's own)."""
    return _builtin_file(name).read_text()


#: Limits of a scenario file, checked before it is validated (so no file can hang the loader).
MAX_FILE_BYTES = 4_000_000
MAX_DEPTH = 32
MAX_LIST = 10_000
MAX_VALUES = 200_000


def _child_path(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


def _scan_yaml(text: str, source: str) -> None:
    """Check a YAML text's shape from its parse events, before anything is built from it.

    Rejects (naming the field) duplicate keys, nesting deeper than MAX_DEPTH, lists longer
    than MAX_LIST and more than MAX_VALUES values in all, aliases expanded (so an alias bomb
    is refused too). The events come from libyaml and need no recursion.
    """
    stack: list[dict] = []  # open containers: kind, path, keys, key, expect_key, index, start, anchor
    anchors: dict[str, int] = {}
    total = 0

    def fail(path: str, what: str) -> None:
        where = f"{path}: " if path else ""
        raise ScenarioError(f"scenario {source} is invalid:\n  {where}{what}")

    def node_path() -> str:
        if not stack:
            return ""
        top = stack[-1]
        if top["kind"] == "seq":
            return _child_path(top["path"], top["index"])
        return top["path"] if top["expect_key"] else _child_path(top["path"], top["key"])

    def done() -> None:
        if not stack:
            return
        top = stack[-1]
        if top["kind"] == "seq":
            top["index"] += 1
            if top["index"] > MAX_LIST:
                fail(top["path"], f"a list of more than {MAX_LIST} entries")
        else:
            top["expect_key"] = not top["expect_key"]

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    for event in yaml.parse(text, Loader=loader):
        if isinstance(event, (yaml.ScalarEvent, yaml.AliasEvent, yaml.CollectionStartEvent)):
            path = node_path()
            if stack and stack[-1]["kind"] == "map" and stack[-1]["expect_key"]:
                top = stack[-1]
                if not isinstance(event, yaml.ScalarEvent):
                    fail(top["path"], "a key must be a plain name, not a list or a mapping")
                if event.value in top["keys"]:
                    fail(_child_path(top["path"], event.value), "this key appears twice; keep one")
                top["keys"].add(event.value)
                top["key"] = event.value
                top["expect_key"] = False
                continue
            if isinstance(event, yaml.AliasEvent):
                total += anchors.get(event.anchor, 1)
            else:
                total += 1
            if total > MAX_VALUES:
                fail(
                    "", f"the file holds more than {MAX_VALUES} values, aliases expanded (reached at {path})"
                )
            if isinstance(event, yaml.CollectionStartEvent):
                if len(stack) >= MAX_DEPTH:
                    fail(path, f"nested more than {MAX_DEPTH} levels deep")
                kind = "seq" if isinstance(event, yaml.SequenceStartEvent) else "map"
                stack.append(
                    {
                        "kind": kind,
                        "path": path,
                        "keys": set(),
                        "key": None,
                        "expect_key": True,
                        "index": 0,
                        "start": total,
                        "anchor": event.anchor,
                    }
                )
                continue
            if isinstance(event, yaml.ScalarEvent) and event.anchor:  # an alias's anchor is its target
                anchors[event.anchor] = 1
            done()
        elif isinstance(event, yaml.CollectionEndEvent):
            top = stack.pop()
            if top["anchor"]:
                anchors[top["anchor"]] = total - top["start"] + 1
            done()


def _read_text(path: Path) -> str:
    """The text of a scenario file, or a ScenarioError naming the file and what is wrong."""
    if path.is_dir():
        raise ScenarioError(
            f"scenario {path} is a folder, not a scenario file: give the path of a .yaml file"
        )
    if not path.exists():
        raise ScenarioError(f"scenario file {path} does not exist")
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(
                f"scenario {path} is {size / 1e6:.1f} MB; a scenario file is at most "
                f"{MAX_FILE_BYTES / 1e6:g} MB"
            )
        raw = path.read_bytes()
    except OSError as e:
        raise ScenarioError(f"scenario {path} cannot be read: {e.strerror}") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ScenarioError(
            f"scenario {path} is not UTF-8 text (byte {e.start}: {e.reason}); save it as UTF-8 YAML"
        ) from None


def parse_yaml(text: str, source: str) -> dict:
    """The mapping of a scenario's YAML text, its shape checked first (see :func:`_scan_yaml`)."""
    try:
        _scan_yaml(text, source)
        data = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as e:
        raise ScenarioError(f"scenario {source} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {source} must be a YAML mapping of fields (name: ..., agents: ...)")
    return data


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (see :func:`builtin_scenarios`) or a YAML file by path."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        text, base_dir, source = _read_text(path), path.parent.resolve(), str(path)
    else:
        ref = _builtin_file(str(name_or_path))
        text, base_dir, source = ref.read_text(), Path(str(ref)).parent, f"'{name_or_path}'"
    return parse_scenario(parse_yaml(text, source), source, base_dir)
