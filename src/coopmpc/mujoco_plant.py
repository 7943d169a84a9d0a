"""An independent plant: the team and the object simulated by the MuJoCo physics engine.

:class:`MujocoPlant` honours the contract of :class:`coopmpc.simulation.Plant` (``theta``,
``record``, ``step(x, u, t0, h) -> (ts, xs)``) but shares none of its model: instead of
integrating the reduced closed-chain dynamics f(x, u; theta), it builds an MJCF model from the
agents' kinematic chains (one body per link, slide and hinge joints, the links' inertials),
the object as a free body, and a stiff ``weld`` equality per grasp, and lets MuJoCo integrate
all the joints and the object's six coordinates under the welds' constraint forces.

Inputs are applied by motors with a ``site`` transmission: one per agent and task direction at
the end-effector site, measured in a world-fixed reference site (``refsite``), so that MuJoCo
applies the generalised force ``J_i^T S^T u_i`` with its own end-effector Jacobian at every
step (its moment arms are ``mj_jacSite`` projected on the gear); six more at the object frame's
origin apply the external wrench ``theta[10:16]`` (world axes, moment about that origin).
The controls are constant over a sample, so the steps run inside MuJoCo without Python in the
loop.

An agent with more joints than task coordinates (TIAGo's base and arm, an aerial base with an
arm) has null-space motion that its end-effector's does not determine. The model fixes it by
the redundancy resolution ``q_dot_i = J^W_i v_i`` (docs/model.md D2), held by an ideal
null-space force. Here it is a constraint of MuJoCo's own, solved with the welds: the
resolution admits the rates with ``A_i q_dot_i = 0``, ``A_i = Z_i^T W_i`` (Z_i a basis of the
null space of J_i), and each row of A_i is a fixed tendon with an equality constraint on its
velocity (:func:`null_space_rows`); the rows depend on the configuration, so they are set
before every MuJoCo step, and such teams step from Python, one MuJoCo step at a time.

Requires MuJoCo (``pip install "mujoco>=3.2"``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import casadi as ca
import numpy as np

from coopmpc.geometry import rotation_to_euler, rpy_to_rotation
from coopmpc.object import OBJECT_PARAMETERS, Body
from coopmpc.robots import Joint
from coopmpc.system import Agent, System

try:
    import mujoco
except ImportError as error:  # pragma: no cover - depends on the environment
    raise ImportError('coopmpc.mujoco_plant needs MuJoCo: pip install "mujoco>=3.2"') from error

#: Mass (kg) and principal inertia (kg m^2) given to a moving link that has none: MuJoCo
#: rejects moving bodies lighter than mjMINVAL (1e-15), such as the massless frames between a
#: base's slide joints. Relative to the agents' kilograms their effect is some 1e-10. A link
#: with mass but a singular inertia (a point mass, such as TIAGo's arm_tool_link) gets
#: TINY_INERTIA added on the diagonal: MuJoCo needs positive principal inertias.
TINY_MASS = 1e-9
TINY_INERTIA = 1e-12

#: The welds' constraint softness: time constant 0.5 ms, critically damped, impedance 0.9999
#: (the grasp is held within about 1e-6 m at the default timestep).
WELD_SOLREF = "0.0005 1"
WELD_SOLIMP = "0.9999 0.9999 0.001"

#: MuJoCo's warnings of a diverged simulation (it resets the state when it meets one).
UNSTABLE = (
    mujoco.mjtWarning.mjWARN_BADCTRL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)

#: Iterations that find the null-space force of redundant agents at a state set from outside
#: (each one constraint solve at that state, carrying its force over; see ``_hold_null_spaces``).
NULL_SPACE_SETTLING = 30

WORLD_SITE = "world"
OBJECT_BODY = "object"
OBJECT_ORIGIN_SITE = "object/origin"


def _numbers(values: np.ndarray | tuple[float, ...] | list[float]) -> str:
    """MJCF text of a vector: each number's shortest text that reads back exactly."""
    return " ".join(repr(float(v) + 0.0) for v in np.ravel(values))


def _quaternion(R: np.ndarray) -> np.ndarray:
    """MuJoCo's quaternion (w, x, y, z) of a rotation matrix."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, float).ravel())
    return quat


def _rotation(quat: np.ndarray) -> np.ndarray:
    """The rotation matrix of a MuJoCo quaternion (w, x, y, z)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, float))
    return R.reshape(3, 3)


def _euler(R: np.ndarray) -> np.ndarray:
    """x-y-z Euler angles of a rotation matrix (:func:`coopmpc.geometry.rotation_to_euler`)."""
    return np.array(rotation_to_euler(ca.DM(R))).ravel()


def _rpy_rotation(rpy: tuple[float, float, float]) -> np.ndarray:
    """The rotation of a URDF roll-pitch-yaw triple."""
    return np.array(rpy_to_rotation(ca.DM(rpy)))


def _placed(parent: ET.Element, tag: str, name: str, xyz: np.ndarray, R: np.ndarray) -> ET.Element:
    """A named child element at position ``xyz`` and rotation ``R`` in its parent's frame."""
    return ET.SubElement(parent, tag, name=name, pos=_numbers(xyz), quat=_numbers(_quaternion(R)))


def _inertial(body: ET.Element, mass: float, com: np.ndarray, inertia: np.ndarray) -> None:
    """The body's mass, centre of mass and full inertia about it (body frame)."""
    I = np.asarray(inertia, float)
    ET.SubElement(
        body,
        "inertial",
        pos=_numbers(com),
        mass=_numbers([mass]),
        fullinertia=_numbers([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]),
    )


def _link_inertial(body: ET.Element, joint: Joint) -> None:
    """The inertial of a joint's child link; :data:`TINY_MASS` if it has none but moves."""
    link = joint.child
    inertia = np.array(link.inertia, float)
    if link.mass > 0.0 or np.any(inertia):
        if np.linalg.eigvalsh(inertia)[0] < TINY_INERTIA:
            inertia += TINY_INERTIA * np.eye(3)
        _inertial(body, link.mass, np.array(link.com), inertia)
    elif joint.kind != "fixed":
        _inertial(body, TINY_MASS, np.zeros(3), TINY_INERTIA * np.eye(3))


def _joint(body: ET.Element, name: str, joint: Joint) -> None:
    """A slide (prismatic) or hinge (revolute) joint at the body's origin; none if fixed."""
    if joint.kind == "fixed":
        return
    axis = np.asarray(joint.axis, float)
    if joint.kind == "prismatic" and not np.isclose(np.linalg.norm(axis), 1.0, rtol=0.0, atol=1e-9):
        raise ValueError(
            f"prismatic joint '{name}' has axis {joint.axis}, not a unit vector: MuJoCo would normalise "
            "it and so scale the joint coordinate"
        )
    kind = {"prismatic": "slide", "revolute": "hinge"}[joint.kind]
    ET.SubElement(body, "joint", name=name, type=kind, axis=_numbers(axis))


def _ellipsoid(body: ET.Element, name: str, ellipsoid: Body, collides: bool) -> None:
    """A bounding ellipsoid (centre and shape matrix in the body frame) as an ellipsoid geom."""
    eigenvalues, axes = np.linalg.eigh(np.asarray(ellipsoid.shape, float))
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    flag = "1" if collides else "0"
    geom = _placed(body, "geom", name, np.array(ellipsoid.center), axes)
    geom.attrib.update(
        type="ellipsoid",
        size=_numbers(1.0 / np.sqrt(eigenvalues)),
        contype=flag,
        conaffinity=flag,
        rgba="0.5 0.6 0.8 0.3",
    )


def _agent_chain(parent: ET.Element, agent: Agent, collides: bool) -> ET.Element:
    """The agent's links as nested bodies, its bounding ellipsoid, and its end-effector site.

    Returns the body carrying the bounding ellipsoid (for contact exclusions).
    """
    bodies = {}
    for joint in agent.chain.joints:
        name = f"{agent.name}/{joint.child.name}"
        parent = _placed(parent, "body", name, np.array(joint.origin_xyz), _rpy_rotation(joint.origin_rpy))
        _joint(parent, f"{agent.name}/{joint.name}", joint)
        _link_inertial(parent, joint)
        bodies[joint.child.name] = parent
    tool = _placed(
        parent,
        "body",
        f"{agent.name}/ee",
        np.array(agent.chain.tool_xyz),
        _rpy_rotation(agent.chain.tool_rpy),
    )
    ET.SubElement(tool, "site", name=end_effector_site(agent))
    bodies["ee"] = tool
    frame = bodies[agent.body.frame]
    _ellipsoid(frame, f"{agent.name}/bounds", agent.body, collides)
    return frame


def null_space_tendon(agent: Agent, k: int) -> str:
    """The name of a redundant agent's k-th null-space tendon (and of its equality)."""
    return f"{agent.name}/null_space_{k}"


def end_effector_site(agent: Agent) -> str:
    """Name of the site at the agent's end-effector frame E_i."""
    return f"{agent.name}/ee"


def grasp_site(agent: Agent) -> str:
    """Name of the object's site where agent's end-effector frame is welded (the grasp)."""
    return f"object/grasp/{agent.name}"


def _object(worldbody: ET.Element, system: System, theta: np.ndarray, collides: bool) -> None:
    """The object as a free body (frame O), its inertial from theta, its grasp sites."""
    body = ET.SubElement(worldbody, "body", name=OBJECT_BODY)
    ET.SubElement(body, "freejoint", name=OBJECT_BODY)
    Ixx, Iyy, Izz, Ixy, Ixz, Iyz = theta[4:10]
    inertia = np.array([[Ixx, Ixy, Ixz], [Ixy, Iyy, Iyz], [Ixz, Iyz, Izz]])
    _inertial(body, theta[0], theta[1:4], inertia)
    ET.SubElement(body, "site", name=OBJECT_ORIGIN_SITE)
    for agent, grasp in zip(system.agents, system.grasps, strict=True):
        _placed(body, "site", grasp_site(agent), np.array(grasp.xyz), grasp.rotation)
    _ellipsoid(body, "object/bounds", system.object.body, collides)


def _motors(actuator: ET.Element, site: str, gears: np.ndarray, names: list[str]) -> None:
    """One motor per gear row: a wrench along world axes at ``site`` (ctrl = its size)."""
    for name, gear in zip(names, gears, strict=True):
        ET.SubElement(actuator, "motor", name=name, site=site, refsite=WORLD_SITE, gear=_numbers(gear))


def _gravity(system: System) -> np.ndarray:
    """The one gravity of the object and every agent (MuJoCo has a single one)."""
    gravity = np.array(system.object.gravity, float)
    for agent in system.agents:
        if not np.allclose(agent.chain.gravity, gravity, rtol=0.0, atol=1e-12):
            raise ValueError(
                f"agent '{agent.name}' has gravity {agent.chain.gravity} but the object "
                f"{tuple(gravity)}: MuJoCo has one gravity"
            )
    return gravity


def mjcf(
    system: System,
    theta: np.ndarray,
    timestep: float = 2.5e-5,
    integrator: str = "RK4",
    contacts: bool = False,
    floor: bool = False,
) -> str:
    """The MJCF model (XML text) of the team holding the object.

    Per agent a chain of bodies named ``<agent>/<link>`` with joints ``<agent>/<joint>``, the
    end-effector site ``<agent>/ee`` and the bounding ellipsoid as a geom; the object, a free
    body ``object`` whose frame is the object frame O, with its inertial from theta
    (:data:`coopmpc.object.OBJECT_PARAMETERS`); a weld per grasp; ``m`` motors per agent (its
    input u_i, in order) then six on the object (the external wrench). The geoms carry no mass
    and collide only with ``contacts`` (an agent never with the object it is welded to);
    ``floor`` adds the plane z = 0 (a collider too only with ``contacts``).
    """
    collides = bool(contacts)
    root = ET.Element("mujoco", model="coopmpc")
    ET.SubElement(root, "compiler", inertiafromgeom="false")
    defaults = ET.SubElement(root, "default")
    ET.SubElement(defaults, "joint", damping="0", armature="0", frictionloss="0")
    ET.SubElement(
        root,
        "option",
        timestep=_numbers([timestep]),
        gravity=_numbers(_gravity(system)),
        integrator=integrator,
    )
    worldbody = ET.SubElement(root, "worldbody")
    ET.SubElement(worldbody, "site", name=WORLD_SITE)
    if floor:
        flag = "1" if collides else "0"
        ET.SubElement(
            worldbody, "geom", name="floor", type="plane", size="0 0 1", contype=flag, conaffinity=flag
        )
    frames = [_agent_chain(worldbody, agent, collides) for agent in system.agents]
    _object(worldbody, system, np.asarray(theta, float), collides)
    contact = ET.SubElement(root, "contact")
    for frame in frames:
        ET.SubElement(contact, "exclude", body1=frame.get("name"), body2=OBJECT_BODY)
    equality = ET.SubElement(root, "equality")
    for agent in system.agents:
        ET.SubElement(
            equality,
            "weld",
            name=f"grasp/{agent.name}",
            site1=end_effector_site(agent),
            site2=grasp_site(agent),
            solref=WELD_SOLREF,
            solimp=WELD_SOLIMP,
        )
    tendons = ET.SubElement(root, "tendon")
    for agent in system.agents:
        for k in range(agent.chain.nq - system.m):  # a redundant agent's null-space rows
            name = null_space_tendon(agent, k)
            fixed = ET.SubElement(tendons, "fixed", name=name)
            for joint in agent.chain.moving:  # coefficients set at every step
                ET.SubElement(fixed, "joint", joint=f"{agent.name}/{joint.name}", coef="1")
            ET.SubElement(equality, "tendon", name=name, tendon1=name, solref=WELD_SOLREF, solimp=WELD_SOLIMP)
    actuator = ET.SubElement(root, "actuator")
    for i, agent in enumerate(system.agents):
        names = system.input_names[i * system.m : (i + 1) * system.m]
        _motors(actuator, end_effector_site(agent), system.S, names)
    _motors(actuator, OBJECT_ORIGIN_SITE, np.eye(6), [f"object.{p}" for p in OBJECT_PARAMETERS[10:16]])
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _dense_inertia(model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
    """MuJoCo's joint-space inertia as a dense matrix, into ``out`` (MuJoCo 3 keeps it in
    ``data.qM`` and takes it as an argument; MuJoCo 4 reads it from ``data``)."""
    if hasattr(data, "qM"):
        mujoco.mj_fullM(model, out, data.qM)
    else:
        mujoco.mj_fullM(model, data, out)


def null_space_rows(J: np.ndarray, W: np.ndarray) -> np.ndarray:
    """The rows A (unit length) of the velocity constraint ``A q_dot = 0`` that the redundancy
    resolution ``q_dot = J^W v``, ``J^W = W^-1 J^T (J W^-1 J^T)^-1``, imposes (D2 of
    docs/model.md): the rates it admits are those W-orthogonal to the null space of J, so
    ``A = Z^T W`` with Z a basis of that null space. A force ``A^T lambda`` does no work on any
    admitted motion: it is the model's ideal null-space force."""
    m = J.shape[0]
    Z = np.linalg.svd(J)[2][m:].T  # the null space of J (full row rank)
    A = Z.T @ W
    return A / np.linalg.norm(A, axis=1, keepdims=True)


class MujocoPlant:
    """The true system simulated by MuJoCo: ``step(x, u, t0, h)`` advances one sampling period.

    ``theta``: the object's parameters (:data:`coopmpc.object.OBJECT_PARAMETERS`, default the
    model's nominal ones); its inertial part (``theta[:10]``) is built into the model, its
    wrench part (``theta[10:16]``) is read at every ``step``. ``record``: states returned per
    sample. ``timestep``: MuJoCo's step, adjusted so that ``record`` points divide a sample
    evenly. ``integrator``: MuJoCo's ``"RK4"`` (the default: fourth order, so the integration
    error stays below the welds' 1e-6 m) or ``"Euler"`` (semi-implicit, first order, about four
    times cheaper per step). ``contacts``, ``floor``: see :func:`mjcf`.

    Attributes: ``xml`` (the generated MJCF), ``model`` and ``data`` (MuJoCo's).

    An agent with more joints than task coordinates is held on its redundancy resolution by
    MuJoCo constraints set before every step (:func:`null_space_rows`, the module docstring).
    """

    def __init__(
        self,
        system: System,
        theta: np.ndarray | None = None,
        record: int = 10,
        timestep: float = 2.5e-5,
        contacts: bool = False,
        floor: bool = False,
        integrator: str = "RK4",
    ) -> None:
        self.system = system
        self.theta = np.array(system.theta_nominal if theta is None else theta, float)  # its own copy
        self.record, self.timestep = record, timestep
        self._inertial = self.theta[:10].copy()
        self.xml = mjcf(system, self.theta, timestep, integrator, contacts, floor)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.joint_qpos, self.joint_dofs = self._joint_addresses()
        free = self.model.joint(OBJECT_BODY)
        self._object_qpos, self._object_dof = int(free.qposadr[0]), int(free.dofadr[0])
        self._returned: np.ndarray | None = None
        self._redundant = [self._null_space(i) for i, a in enumerate(system.agents) if a.chain.nq > system.m]
        self._mass_matrix = np.zeros((self.model.nv, self.model.nv))

    def _null_space(self, i: int) -> dict:
        """Where agent i's null-space constraints live in MuJoCo's model."""
        agent, model = self.system.agents[i], self.model
        names = [null_space_tendon(agent, k) for k in range(agent.chain.nq - self.system.m)]
        tendons = [model.tendon(name).id for name in names]
        dofs = self.joint_dofs[self.system.q_slices[i]]
        wraps = []  # per tendon: its wraps' addresses, in the order of the agent's joints
        for t in tendons:
            adr = np.arange(model.tendon_adr[t], model.tendon_adr[t] + model.tendon_num[t])
            wrap_dofs = model.jnt_dofadr[model.wrap_objid[adr]]
            wraps.append(np.array([adr[list(wrap_dofs).index(d)] for d in dofs]))
        return {
            "qpos": self.joint_qpos[self.system.q_slices[i]],
            "dofs": dofs,
            "W": None if agent.resolution == "inertia" else np.diag(np.asarray(agent.resolution, float)),
            "wraps": wraps,
            "tendons": np.array(tendons),
            "length0": model.tendon_length0[tendons].copy(),
            "equalities": [model.equality(name).id for name in names],
            "site": model.site(end_effector_site(agent)).id,
        }

    def _joint_addresses(self) -> tuple[np.ndarray, np.ndarray]:
        """qpos and qvel indices of the agents' joints, in the order of q in x."""
        qpos, dofs = [], []
        for agent in self.system.agents:
            for joint in agent.chain.moving:
                mj_joint = self.model.joint(f"{agent.name}/{joint.name}")
                qpos.append(int(mj_joint.qposadr[0]))
                dofs.append(int(mj_joint.dofadr[0]))
        return np.array(qpos), np.array(dofs)

    def step(self, x: np.ndarray, u: np.ndarray, t0: float, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(t, x) at ``record`` points in (t0, t0 + h], the last at t0 + h.

        MuJoCo's state is set from x unless x is the state this plant last returned, in which
        case it continues from its own (full) state.
        """
        if not np.array_equal(self.theta[:10], self._inertial):
            raise ValueError(
                "MujocoPlant: the object's inertial parameters theta[:10] are fixed at construction"
            )
        x = np.asarray(x, float)
        if self._returned is None or not np.array_equal(x, self._returned):
            self.set_state(x)
        substeps = max(1, round(h / (self.record * self.timestep)))
        self.model.opt.timestep = h / (self.record * substeps)
        self.data.time = t0
        self.data.ctrl[:] = np.concatenate([np.ravel(u), self.theta[10:16]])
        xs = []
        previous = x
        for _ in range(self.record):
            if self._redundant:
                for _ in range(substeps):
                    self._hold_null_spaces()
                    mujoco.mj_step(self.model, self.data)
            else:
                mujoco.mj_step(self.model, self.data, nstep=substeps)
            self._check_finite(t0)
            previous = self.state(previous)
            xs.append(previous)
        xs = np.array(xs)
        self._returned = xs[-1].copy()
        return t0 + h * np.arange(1, self.record + 1) / self.record, xs

    def _hold_null_spaces(self) -> None:
        """Each redundant agent's null-space rows at the current state (MuJoCo's own site
        Jacobian, and inertia for ``resolution: inertia``) as its tendons' coefficients, with
        the equalities' lengths set to the current ones: the next step keeps their velocities
        at zero, not a length.

        MuJoCo's constraints are soft: each leaves a share 1 - d (d <= 0.9999, the impedance)
        of the acceleration it is to stop, which for light links (TIAGo's wrist has 4e-6 kg m^2
        about its axis) is a fast drift. So the force the null-space rows needed at the last
        step is carried over as an applied joint force, its part in the span of the new rows
        (``A^T (A A^T)^-1 A tau``: an ideal constraint force still), and the constraint supplies
        only its change. (Carrying the welds' forces over too made the grasps drift more.)"""
        model, data, system = self.model, self.data, self.system
        mujoco.mj_forward(model, data)
        if any(r["W"] is None for r in self._redundant):
            _dense_inertia(model, data, self._mass_matrix)
        jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        equality = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        for r in self._redundant:
            dofs = r["dofs"]
            rows = [np.flatnonzero(equality & (data.efc_id == eq))[0] for eq in r["equalities"]]
            A_old = np.array([model.wrap_prm[adr] for adr in r["wraps"]])
            needed = data.qfrc_applied[dofs] + A_old.T @ data.efc_force[rows]
            mujoco.mj_jacSite(model, data, jacp, jacr, r["site"])
            J = system.S @ np.vstack([jacp[:, dofs], jacr[:, dofs]])
            W = self._mass_matrix[np.ix_(dofs, dofs)] if r["W"] is None else r["W"]
            A = null_space_rows(J, W)
            data.qfrc_applied[dofs] = A.T @ np.linalg.solve(A @ A.T, A @ needed)
            # the rows' inverse weights (what MuJoCo scales their softness by) for these rows, not
            # for the ones the model was compiled with
            rows_full, weighted = np.zeros((len(A), model.nv)), np.zeros((len(A), model.nv))
            rows_full[:, dofs] = A
            mujoco.mj_solveM(model, data, weighted, rows_full)
            model.tendon_invweight0[r["tendons"]] = np.sum(rows_full * weighted, axis=1)
            q = data.qpos[r["qpos"]]
            for row, adr, length0, eq in zip(A, r["wraps"], r["length0"], r["equalities"], strict=True):
                model.wrap_prm[adr] = row
                model.eq_data[eq, 0] = row @ q - length0

    def _check_finite(self, t0: float) -> None:
        """Raise if MuJoCo met a non-finite or huge control or state (it then resets the state)."""
        if any(self.data.warning[int(w)].number for w in UNSTABLE):
            self._returned = None
            raise RuntimeError(
                f"MuJoCo plant diverged in the sample from t = {t0:.3f} s (at t = {self.data.time:.4f} s)"
            )

    def set_state(self, x: np.ndarray) -> None:
        """MuJoCo's state from x: the joints and their rates (``system.qdot``), then the object.

        The object's pose is the mean of those its grasps imply at the end-effector poses (so
        the welds start satisfied when x satisfies the coupled kinematics); its velocity is v_O.
        """
        system, model, data = self.system, self.model, self.data
        m = system.m
        mujoco.mj_resetData(model, data)
        data.qpos[self.joint_qpos] = x[2 * m :]
        data.qvel[self.joint_dofs] = np.array(system.qdot(x)).ravel()
        mujoco.mj_kinematics(model, data)
        p_O, R_O = self._object_pose_from_grasps()
        velocity = system.S.T @ x[m : 2 * m]
        data.qpos[self._object_qpos : self._object_qpos + 3] = p_O
        data.qpos[self._object_qpos + 3 : self._object_qpos + 7] = _quaternion(R_O)
        data.qvel[self._object_dof : self._object_dof + 3] = velocity[:3]
        data.qvel[self._object_dof + 3 : self._object_dof + 6] = R_O.T @ velocity[3:]  # body frame
        mujoco.mj_forward(model, data)
        for _ in range(NULL_SPACE_SETTLING if self._redundant else 0):
            self._hold_null_spaces()  # the null-space force this state needs, before any step

    def _object_pose_from_grasps(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean object pose implied by the end-effector sites (rotation: nearest to the mean)."""
        positions, rotations = [], []
        for agent, grasp in zip(self.system.agents, self.system.grasps, strict=True):
            site = self.data.site(end_effector_site(agent))
            R_O = site.xmat.reshape(3, 3) @ grasp.rotation.T
            positions.append(site.xpos - R_O @ np.array(grasp.xyz))
            rotations.append(R_O)
        U, _, Vt = np.linalg.svd(np.mean(rotations, axis=0))
        R_O = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        return np.mean(positions, axis=0), R_O

    def state(self, near: np.ndarray | None = None) -> np.ndarray:
        """Our x of MuJoCo's state: the object frame's pose and velocity (angular velocity in
        world axes) in the task coordinates, and the joints. Euler angles are taken within
        pi of those of ``near`` (a state) to follow it across the +-pi cut."""
        system, data = self.system, self.data
        qpos = data.qpos[self._object_qpos : self._object_qpos + 7]
        qvel = data.qvel[self._object_dof : self._object_dof + 6]
        R_O = _rotation(qpos[3:])
        eta = _euler(R_O)
        if near is not None:
            eta_near = (system.S.T @ near[: system.m])[3:]
            eta += 2 * np.pi * np.round((eta_near - eta) / (2 * np.pi))
        pose = np.concatenate([qpos[:3], eta])
        velocity = np.concatenate([qvel[:3], R_O @ qvel[3:]])
        return system.state(system.S @ pose, system.S @ velocity, data.qpos[self.joint_qpos])
