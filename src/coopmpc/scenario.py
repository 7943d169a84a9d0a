"""Scenario files: schema, validation, built-in scenarios, and the System they describe.

A scenario is data (YAML): agents, object, grasps, obstacles, initial and desired
states, bounds, weights, horizon and sampling period. :func:`load_scenario` reads a
built-in scenario by name or a file by path and validates it; every rejection names
the field and what is wrong. See ``docs/scenarios.md`` for the format.
"""

from __future__ import annotations

from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import casadi as ca
import numpy as np
import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from coopmpc.geometry import ellipsoid_shape, euler_to_rotation
from coopmpc.object import Body, RigidObject
from coopmpc.robots import Chain, Joint, Link, base_joints, resolve_urdf, urdf_joints, urdf_links
from coopmpc.system import Agent, Grasp, System, selection_matrix

if TYPE_CHECKING:
    from coopmpc.constraints import ConstraintSet

Vec3 = tuple[float, float, float]


class ScenarioError(ValueError):
    """A scenario was rejected; the message names the field and the fix."""


def _spd(matrix: Any, field: str, allow_psd: bool = False) -> np.ndarray:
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
    _spd(v, "inertia")
    return v


SpdInertia = Annotated[list[list[float]] | Vec3, AfterValidator(_check_spd_inertia)]


class Strict(BaseModel):
    """Base model: unknown fields are errors (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Inertial(Strict):
    """Mass, centre of mass and inertia about it (3x3 or diagonal), in the link frame."""

    mass: float = Field(ge=0)
    com: Vec3 = (0.0, 0.0, 0.0)
    inertia: list[list[float]] | Vec3 = (0.0, 0.0, 0.0)

    @field_validator("inertia")
    @classmethod
    def _inertia_psd(cls, v: Any) -> Any:
        _spd(v, "inertia", allow_psd=True)
        return v

    def link(self, name: str) -> Link:
        """As a :class:`Link`."""
        return Link(name, self.mass, self.com, tuple(map(tuple, _spd(self.inertia, "inertia", True))))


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

    joints: list[JointSpec] | None = None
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
    mass: float | None = Field(gt=0)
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
        return v

    @property
    def shape(self) -> np.ndarray:
        """The shape matrix P."""
        return ellipsoid_shape(self.semi_axes, np.array(euler_to_rotation(ca.DM(self.euler))))


class BodySpec(EllipsoidSpec):
    """A bounding ellipsoid attached to a frame of the agent (``base``, a link name, or ``ee``)."""

    frame: str = "base"


class ObstacleSpec(EllipsoidSpec):
    """A static ellipsoidal obstacle O_z."""

    name: str


FromUrdf = Literal["urdf"]


class Bounds(Strict):
    """Joint bounds (None: unbounded), joint speed bounds and the input bound of one agent.

    An entry ``urdf`` takes the joint's limit from the URDF of a URDF arm.
    """

    q_lower: list[float | None | FromUrdf]
    q_upper: list[float | None | FromUrdf]
    qdot_max: list[float | FromUrdf]
    u_max: list[float]


class AgentSpec(Strict):
    """One agent: base, arm, bounding body, grasp, states and bounds."""

    name: str
    base: BaseSpec
    arm: ArmSpec
    body: BodySpec
    grasp: GraspSpec
    q0: list[float]
    q_des: list[float]
    bounds: Bounds
    det_min: float = Field(gt=0, description="epsilon of |det(J J^T)| >= epsilon")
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
    """The grasped object."""

    mass: float = Field(gt=0)
    inertia: SpdInertia
    body: EllipsoidSpec


class Weights(Strict):
    """Cost weights: a scalar (times identity) or a diagonal list."""

    Q: float | list[float]
    R: float | list[float]
    P: Literal["riccati", "Q"] | float | list[float] = "riccati"
    input_cost: Literal["offset", "absolute"] = Field(
        "offset", description="offset: (u - u_des)^T R (u - u_des); absolute: the paper's u^T R u"
    )
    terminal_alpha: float | None = Field(None, gt=0, description="terminal set e^T P e <= alpha")


class ControllerSpec(Strict):
    """Sampled-data NMPC settings."""

    h: float = Field(gt=0, description="sampling period [s]")
    horizon: float = Field(gt=0, description="prediction horizon T_p [s]")
    duration: float = Field(gt=0, description="closed-loop simulated time [s]")
    weights: Weights
    rk_substeps: int = Field(2, ge=1)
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

    @model_validator(mode="after")
    def _horizon_multiple(self) -> ControllerSpec:
        n = self.horizon / self.h
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError(f"horizon {self.horizon} must be a positive multiple of h = {self.h}")
        return self

    @property
    def intervals(self) -> int:
        """Shooting intervals N = T_p / h."""
        return int(round(self.horizon / self.h))


class Scenario(Strict):
    """A complete scenario file."""

    name: str
    description: str = ""
    notes: str = ""
    gravity: Vec3 = (0.0, 0.0, -9.81)
    task: list[str]
    theta_max: float = Field(1.3, gt=0, lt=np.pi / 2, description="theta-bar of Problem 1")
    object: ObjectSpec
    agents: list[AgentSpec] = Field(min_length=1)
    obstacles: list[ObstacleSpec] = []
    object_pose0: list[float]
    object_velocity0: list[float] | None = None
    object_pose_des: list[float]
    controller: ControllerSpec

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
            nq = n if n is not None else len(a.q0)
            if a.resolution != "inertia" and len(a.resolution) != nq:
                raise ValueError(f"{where}.resolution has {len(a.resolution)} weights; it needs {nq}")
            for key in ("q0", "q_des"):
                if len(getattr(a, key)) != nq:
                    raise ValueError(f"{where}.{key} has {len(getattr(a, key))} entries; it needs {nq}")
            for key, size in (("q_lower", nq), ("q_upper", nq), ("qdot_max", nq), ("u_max", m)):
                if len(getattr(a.bounds, key)) != size:
                    raise ValueError(
                        f"{where}.bounds.{key} has {len(getattr(a.bounds, key))}; it needs {size}"
                    )
        return self

    @property
    def nq(self) -> int:
        """Total number of joint coordinates."""
        return sum(len(a.q0) for a in self.agents)

    @cached_property
    def state_set(self) -> ConstraintSet:
        """The state constraints of the scenario's system (built once, shared by the validation,
        the OCP and the audit)."""
        from coopmpc.constraints import state_constraints  # noqa: PLC0415 (constraints need System)

        return state_constraints(self, self.system)

    @cached_property
    def system(self) -> System:
        """The coupled model this scenario describes (built once)."""
        return build_system(self)

    def x0(self) -> np.ndarray:
        """Initial state [x_O, v_O, q]."""
        v0 = self.object_velocity0 or [0.0] * len(self.task)
        return self.system.state(self.object_pose0, v0, np.concatenate([a.q0 for a in self.agents]))

    def x_des(self) -> np.ndarray:
        """Desired state [x_O_des, 0, q_des]."""
        q = np.concatenate([a.q_des for a in self.agents])
        return self.system.state(self.object_pose_des, np.zeros(len(self.task)), q)

    def _bound(self, key: str, attribute: str, missing: float) -> np.ndarray:
        """Stacked bounds ``key`` of every agent, ``urdf`` entries read from the joints' ``attribute``."""
        out = []
        for spec, agent in zip(self.agents, self.system.agents, strict=True):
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

    def q_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Stacked joint bounds (inf where unbounded)."""
        return self._bound("q_lower", "lower", -np.inf), self._bound("q_upper", "upper", np.inf)

    def qdot_max(self) -> np.ndarray:
        """Stacked joint speed bounds."""
        return self._bound("qdot_max", "velocity", np.inf)


def _agent(spec: AgentSpec, gravity: Vec3, base_dir: Path) -> Agent:
    urdf = resolve_urdf(spec.arm.urdf, base_dir) if spec.arm.urdf is not None else None
    if spec.base.mass is not None:
        base_link = Link(
            "base", spec.base.mass, (0.0, 0.0, 0.0), tuple(map(tuple, _spd(spec.base.inertia, "inertia")))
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
        Joint("mount", "fixed", Link("mount"), origin_xyz=spec.base.mount.xyz, origin_rpy=spec.base.mount.rpy)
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
    return Agent(
        spec.name, chain, Body(frame, spec.body.center, tuple(map(tuple, spec.body.shape))), resolution
    )


def build_system(scenario: Scenario, base_dir: Path | None = None) -> System:
    """The :class:`System` of a scenario."""
    base_dir = base_dir or Path.cwd()
    obj = RigidObject(
        scenario.object.mass,
        tuple(map(tuple, _spd(scenario.object.inertia, "inertia"))),
        Body("object", scenario.object.body.center, tuple(map(tuple, scenario.object.body.shape))),
        scenario.gravity,
    )
    agents = [_agent(a, scenario.gravity, base_dir) for a in scenario.agents]
    grasps = [Grasp(a.grasp.xyz, a.grasp.euler) for a in scenario.agents]
    return System(obj, agents, grasps, tuple(scenario.task))


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with coopmpc."""
    files = resources.files("coopmpc") / "scenarios"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".yaml"))


def _format_validation(e: ValidationError, source: str) -> str:
    lines = [f"scenario {source} is invalid:"]
    for err in e.errors():
        loc = ".".join(str(p) if not isinstance(p, int) else f"[{p}]" for p in err["loc"]).replace(".[", "[")
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  {loc or '(top level)'}: {msg}")
    return "\n".join(lines)


def parse_scenario(data: dict, source: str = "<dict>", base_dir: Path | None = None) -> Scenario:
    """Validate scenario data (schema, then physics) and return the :class:`Scenario`."""
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(_format_validation(e, source)) from None
    try:
        scenario.__dict__["system"] = build_system(scenario, base_dir)
    except (ValueError, OSError) as e:
        raise ScenarioError(f"scenario {source} is invalid:\n  {e}") from None
    check_physics(scenario, source)
    return scenario


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (see :func:`builtin_scenarios`) or a YAML file by path."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.exists():
            raise ScenarioError(f"scenario file {path} does not exist")
        text, base_dir, source = path.read_text(), path.parent.resolve(), str(path)
    else:
        ref = resources.files("coopmpc") / "scenarios" / f"{name_or_path}.yaml"
        if not ref.is_file():
            raise ScenarioError(
                f"no built-in scenario '{name_or_path}'; built-in ones are {builtin_scenarios()}, "
                "or give the path of a .yaml file"
            )
        text, base_dir, source = ref.read_text(), Path(str(ref)).parent, f"'{name_or_path}'"
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ScenarioError(f"scenario {source} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {source} must be a YAML mapping of fields")
    return parse_scenario(data, source, base_dir)


GRASP_TOLERANCE = 1e-4


def check_physics(scenario: Scenario, source: str = "") -> None:
    """Reject states inconsistent with the grasps, in an obstacle, or at a singularity or bound."""
    from coopmpc.constraints import state_constraint_report  # noqa: PLC0415 (constraints need System)

    system = scenario.system
    problems = []
    for label, x in (("initial", scenario.x0()), ("desired", scenario.x_des())):
        r = np.array(system.grasp_residual(x)).reshape(system.n_agents, -1)
        for i, a in enumerate(scenario.agents):
            err = float(np.linalg.norm(r[i]))
            if err > GRASP_TOLERANCE:
                key = "q0" if label == "initial" else "q_des"
                q_fix, res = system.inverse_kinematics(
                    scenario.object_pose0 if label == "initial" else scenario.object_pose_des,
                    x[2 * system.m :],
                )
                hint = (
                    f"; joints consistent with the object pose would be "
                    f"{np.round(q_fix[system.q_slices[i]], 6).tolist()}"
                    if res < 1e-9
                    else ""
                )
                problems.append(
                    f"agents[{i}] ({a.name}).{key}: the {label} state is not consistent with the grasp: "
                    f"residual {err:.3g} (tolerance {GRASP_TOLERANCE}){hint}"
                )
        for msg in state_constraint_report(scenario, x):
            problems.append(f"{label} state: {msg}")
    if problems:
        raise ScenarioError(f"scenario {source} is invalid:\n  " + "\n  ".join(problems))
