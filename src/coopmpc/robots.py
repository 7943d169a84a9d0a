"""Robotic agents: a moving base carrying a serial arm (paper, section 3.1.1).

A :class:`Chain` is an immutable description (joints and links). The free
functions below compute its kinematics and dynamics over CasADi symbols:
forward kinematics, the geometric Jacobian, the joint-space inertia ``B_i``,
Coriolis ``N_i`` (Christoffel symbols) and gravity ``g_qi`` of the Lagrangian
model (eq. manipulator joint space dynamics), and the task-space ``M_i``,
``C_i``, ``g_i`` (eq. manipulator task space dynamics).

The base is a chain of joints too: translations along the world axes ``x, y, z``
and x-y-z Euler angles ``phi, theta, psi`` as revolute joints about the
successive axes, so that the Jacobian of the whole chain with respect to
``q_i = [p_B, eta_B, alpha]`` is the paper's agent Jacobian ``J_i`` of eq.
(diff_kinematics_2), including its ``J_B(eta_B)`` block.
"""

from __future__ import annotations

import os
import sys
import sysconfig
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

from coopmpc.geometry import rot_axis, rpy_to_rotation

GRAVITY = np.array([0.0, 0.0, -9.81])

JointKind = Literal["revolute", "prismatic", "fixed"]

BASE_DOFS = {
    "x": ("prismatic", (1.0, 0.0, 0.0)),
    "y": ("prismatic", (0.0, 1.0, 0.0)),
    "z": ("prismatic", (0.0, 0.0, 1.0)),
    "phi": ("revolute", (1.0, 0.0, 0.0)),
    "theta": ("revolute", (0.0, 1.0, 0.0)),
    "psi": ("revolute", (0.0, 0.0, 1.0)),
}


@dataclass(frozen=True)
class Link:
    """A rigid body: mass, centre of mass and inertia about it, in the link frame."""

    name: str
    mass: float = 0.0
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: tuple[tuple[float, ...], ...] = ((0.0,) * 3,) * 3


@dataclass(frozen=True)
class Joint:
    """A joint between its parent frame and its child link's frame.

    The child frame is ``T_parent * T_origin * T_motion(q)``; ``axis`` is expressed
    in the joint (child) frame. ``fixed`` joints carry no coordinate.
    """

    name: str
    kind: JointKind
    child: Link
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    origin_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lower: float | None = None
    upper: float | None = None
    velocity: float | None = None


@dataclass(frozen=True)
class Chain:
    """A serial chain of joints from the world frame to the end-effector.

    ``tool_xyz``/``tool_rpy`` place the end-effector frame in the last link's frame.
    """

    joints: tuple[Joint, ...]
    tool_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tool_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gravity: tuple[float, float, float] = tuple(GRAVITY)

    @property
    def moving(self) -> list[Joint]:
        """Joints that carry a coordinate, in the order of q."""
        return [j for j in self.joints if j.kind != "fixed"]

    @property
    def nq(self) -> int:
        """Number of joint coordinates."""
        return len(self.moving)

    @property
    def joint_names(self) -> list[str]:
        """Names of the joint coordinates, in the order of q."""
        return [j.name for j in self.moving]

    def frame_names(self) -> list[str]:
        """Names of the link frames, in chain order, then ``"ee"``."""
        return [j.child.name for j in self.joints] + ["ee"]


@dataclass(frozen=True)
class Frame:
    """A frame computed by forward kinematics: origin, rotation, and joint axes before it."""

    p: ca.SX
    R: ca.SX
    link: Link | None = None
    axes: tuple = field(default=())  # ((kind, world axis, world origin, q index), ...)


def forward_kinematics(chain: Chain, q: ca.SX) -> dict[str, Frame]:
    """World pose of every link frame and of the end-effector ``"ee"`` for joints q."""
    p = ca.DM.zeros(3)
    R = ca.DM.eye(3)
    frames: dict[str, Frame] = {}
    axes: list = []
    k = 0
    for joint in chain.joints:
        p = p + R @ ca.DM(joint.origin_xyz)
        R = R @ rpy_to_rotation(ca.DM(joint.origin_rpy))
        if joint.kind != "fixed":
            axis_world = R @ ca.DM(joint.axis)
            axes.append((joint.kind, axis_world, p, k))
            if joint.kind == "revolute":
                R = R @ rot_axis(np.array(joint.axis), q[k])
            else:
                p = p + axis_world * q[k]
            k += 1
        frames[joint.child.name] = Frame(p, R, joint.child, tuple(axes))
    p_ee = p + R @ ca.DM(chain.tool_xyz)
    R_ee = R @ rpy_to_rotation(ca.DM(chain.tool_rpy))
    frames["ee"] = Frame(p_ee, R_ee, None, tuple(axes))
    return frames


def geometric_jacobian(frame: Frame, point: ca.SX, nq: int) -> ca.SX:
    """6 x nq geometric Jacobian [v; omega] (world axes) of a point fixed to a frame."""
    cols = []
    indices = {a[3]: a for a in frame.axes}
    for k in range(nq):
        if k not in indices:
            cols.append(ca.DM.zeros(6, 1))
            continue
        kind, z, o, _ = indices[k]
        if kind == "revolute":
            cols.append(ca.vertcat(ca.cross(z, point - o), z))
        else:
            cols.append(ca.vertcat(z, ca.DM.zeros(3, 1)))
    return ca.horzcat(*cols)


def joint_space_dynamics(chain: Chain, q: ca.SX, qdot: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """B(q), N(q, qdot) and g_q(q) of eq. (manipulator joint space dynamics).

    ``B`` is the composite rigid-body inertia sum over links of
    ``m Jv^T Jv + Jw^T R I R^T Jw``; ``N`` uses the Christoffel symbols of B, so that
    ``B_dot - 2 N`` is skew-symmetric; ``g_q = -sum m Jv^T gravity``.
    q and qdot must be SX symbols (N differentiates B).
    """
    nq = chain.nq
    frames = forward_kinematics(chain, q)
    B = ca.SX.zeros(nq, nq)
    g_q = ca.SX.zeros(nq)
    gravity = ca.DM(chain.gravity)
    for joint in chain.joints:
        link = joint.child
        if link.mass == 0.0 and not np.any(link.inertia):
            continue
        fr = frames[link.name]
        c = fr.p + fr.R @ ca.DM(link.com)
        J = geometric_jacobian(fr, c, nq)
        Jv, Jw = J[:3, :], J[3:, :]
        I_world = fr.R @ ca.DM(np.array(link.inertia, dtype=float)) @ fr.R.T
        B += link.mass * (Jv.T @ Jv) + Jw.T @ I_world @ Jw
        g_q -= link.mass * (Jv.T @ gravity)
    dB = [ca.jacobian(B[:, j], q) for j in range(nq)]  # dB[j][k, i] = dB_kj / dq_i
    N = ca.SX.zeros(nq, nq)
    for k in range(nq):
        for j in range(nq):
            # Christoffel symbols c_ijk = 1/2 (dB_kj/dq_i + dB_ki/dq_j - dB_ij/dq_k)
            acc = 0
            for i in range(nq):
                c_ijk = 0.5 * (dB[j][k, i] + dB[i][k, j] - dB[j][i, k])
                acc += c_ijk * qdot[i]
            N[k, j] = acc
    return B, N, g_q


def inverse_dynamics(chain: Chain, q: ca.SX, qdot: ca.SX, qddot: ca.SX) -> ca.SX:
    """tau = B(q) qddot + N(q, qdot) qdot + g_q(q): recursive Newton-Euler, in world axes.

    Forward pass: angular velocity and acceleration of each link and the linear
    acceleration of its frame origin, with the world accelerating at ``-gravity``;
    backward pass: the force and the moment about the frame origin that each link
    and its descendants need, projected on the joint axes. About 2n vector
    operations instead of the O(n^3) of B and the Christoffel symbols, so it is the
    cheap way to the bias terms of long chains.
    """
    frames = forward_kinematics(chain, q)
    w = ca.DM.zeros(3)
    dw = ca.DM.zeros(3)
    r = ca.DM.zeros(3)
    a = -ca.DM(chain.gravity)
    forward = []  # (joint, axis, k, origin, angular velocity, angular acceleration, com acceleration, com)
    axes = {}
    for joint in chain.joints:
        fr = frames[joint.child.name]
        r_new = fr.p
        a = a + ca.cross(dw, r_new - r) + ca.cross(w, ca.cross(w, r_new - r))
        k = None
        if joint.kind != "fixed":
            kind, z, _, k = fr.axes[-1]
            axes[joint.name] = z
            if kind == "revolute":
                dw = dw + z * qddot[k] + ca.cross(w, z) * qdot[k]
                w = w + z * qdot[k]
            else:
                a = a + z * qddot[k] + 2 * ca.cross(w, z) * qdot[k]
        r = r_new
        link = joint.child
        c = fr.p + fr.R @ ca.DM(link.com)
        a_c = a + ca.cross(dw, c - r) + ca.cross(w, ca.cross(w, c - r))
        forward.append((joint, k, r, w, dw, a_c, c, fr.R))
    tau = [None] * chain.nq
    force = ca.DM.zeros(3)
    moment = ca.DM.zeros(3)  # about the origin of the previous link frame visited (r_child)
    r_child = None
    for joint, k, r, w, dw, a_c, c, R in reversed(forward):
        link = joint.child
        if r_child is not None:
            moment = moment + ca.cross(r_child - r, force)
        I_world = R @ ca.DM(np.array(link.inertia, dtype=float)) @ R.T
        f_link = link.mass * a_c
        moment = moment + I_world @ dw + ca.cross(w, I_world @ w) + ca.cross(c - r, f_link)
        force = force + f_link
        r_child = r
        if k is not None:
            z = axes[joint.name]
            tau[k] = ca.dot(z, moment) if joint.kind == "revolute" else ca.dot(z, force)
    return ca.vertcat(*tau)


def potential_energy(chain: Chain, q: ca.SX) -> ca.SX:
    """Gravitational potential energy of the chain's links, - sum m gravity^T c."""
    frames = forward_kinematics(chain, q)
    U = 0
    for joint in chain.joints:
        link = joint.child
        fr = frames[link.name]
        U -= link.mass * ca.dot(ca.DM(chain.gravity), fr.p + fr.R @ ca.DM(link.com))
    return U


def time_derivative(expr: ca.SX, q: ca.SX, qdot: ca.SX) -> ca.SX:
    """d/dt of an expression of q along qdot (chain rule, entry by entry)."""
    flat = ca.vec(expr)
    return ca.reshape(ca.jtimes(flat, q, qdot), expr.shape[0], expr.shape[1])


def resolved_rates(J: ca.SX, X: ca.SX | ca.DM, weight: ca.SX | np.ndarray | None = None) -> ca.SX:
    """J^W X: joint rates that produce the task rates X (columns) through J (redundancy resolution).

    For a square J this is ``J^-1 X``. For a redundant agent (more joints than task
    coordinates, J of full row rank) it is the weighted right inverse
    ``J^W = W^-1 J^T (J W^-1 J^T)^-1``: of all ``q_dot`` with ``J q_dot = v`` the one of
    least ``q_dot^T W q_dot``. ``weight`` is W (nq x nq, symmetric positive definite),
    ``None`` for the identity; ``W = B_i`` gives the paper's dynamically consistent
    inverse ``Jbar = B^-1 J^T M_i``.
    """
    rows, cols = J.shape
    if rows == cols:
        return ca.solve(J, X)
    if rows > cols:
        raise ValueError(
            f"agent Jacobian is {rows}x{cols}: fewer joints than task coordinates; the agent cannot "
            "follow the object: give it at least as many joints as the object has task coordinates"
        )
    W = ca.DM(weight) if isinstance(weight, np.ndarray) else weight
    W_inv_Jt = J.T if W is None else ca.solve(W, J.T)
    return W_inv_Jt @ ca.solve(J @ W_inv_Jt, X)


def task_space_dynamics(
    J: ca.SX,
    B: ca.SX,
    N: ca.SX,
    g_q: ca.SX,
    q: ca.SX,
    qdot: ca.SX,
    weight: ca.SX | np.ndarray | None = None,
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Task-space M_i, C_i, g_i of eq. (manipulator task space dynamics).

    With ``J^W`` the resolution of :func:`resolved_rates` (``q_dot = J^W v``):
    ``M = J^W^T B J^W``, ``C = J^W^T (B d/dt(J^W) + N J^W)``, ``g = J^W^T g_q``. For a
    square J, ``J^W = J^-1`` and these are the paper's ``M = (J B^-1 J^T)^-1``,
    ``C = M (J B^-1 N - J_dot) J^-1``, ``g = M J B^-1 g_q``; for a redundant J with
    ``W = B`` they are the paper's too (``J^W = Jbar``). ``M_dot - 2 C`` is skew.
    """
    J_w = resolved_rates(J, ca.DM.eye(J.shape[0]), weight)
    J_w_dot = time_derivative(J_w, q, qdot)
    M = J_w.T @ B @ J_w
    M = 0.5 * (M + M.T)
    C = J_w.T @ (B @ J_w_dot + N @ J_w)
    g = J_w.T @ g_q
    return M, C, g


# ----------------------------------------------------------------------------- builders


#: The frame where an agent's arm sits on its base (after the base's own x, y, ... joints).
MOUNT = "mount"


def base_joints(dofs: list[str], link: Link) -> list[Joint]:
    """Base coordinates as joints: world translations then x-y-z Euler angles.

    The last joint carries the base body ``link``; dofs must appear in the order
    x, y, z, phi, theta, psi (any subset).
    """
    order = list(BASE_DOFS)
    if [d for d in order if d in dofs] != list(dofs) or len(set(dofs)) != len(dofs):
        raise ValueError(f"base dofs {dofs} must be a subset of {order} in that order")
    joints = []
    for k, name in enumerate(dofs):
        kind, axis = BASE_DOFS[name]
        child = link if k == len(dofs) - 1 else Link(f"{link.name}_{name}")
        joints.append(Joint(name=f"base_{name}", kind=kind, child=child, axis=axis))
    if not dofs:
        joints.append(Joint(name="base_fixed", kind="fixed", child=link))
    return joints


def rod_link(name: str, mass: float, length: float, axis: int = 2) -> Link:
    """A thin uniform rod along one axis of its frame, starting at the frame origin."""
    com = [0.0, 0.0, 0.0]
    com[axis] = length / 2
    inertia = np.full(3, mass * length**2 / 12)
    inertia[axis] = 1e-6 * mass * length**2  # thin rod: negligible spin inertia
    return Link(name, mass, tuple(com), tuple(map(tuple, np.diag(inertia))))


def _floats(text: str | None, n: int = 3) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split()) if text else (0.0,) * n


def robot_model_dirs() -> list[Path]:
    """Folders searched for ``package://<package>/...`` URDF paths, in order.

    ``ROS_PACKAGE_PATH`` entries, ``EXAMPLE_ROBOT_DATA_MODEL_DIR``, then the ``robots``
    folder of the example-robot-data package (``pip install coopmpc[robots]``) under the
    Python prefixes and ``/opt/openrobots``.
    """
    dirs = [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
    if os.environ.get("EXAMPLE_ROBOT_DATA_MODEL_DIR"):
        dirs.append(Path(os.environ["EXAMPLE_ROBOT_DATA_MODEL_DIR"]))
    prefixes = [
        Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix",
        Path(sys.prefix),
        Path("/opt/openrobots"),
    ]
    dirs += [p / "share" / "example-robot-data" / "robots" for p in prefixes]
    return dirs


def resolve_urdf(path: str, base_dir: Path) -> Path:
    """The file of a URDF path: ``package://<package>/<file>`` (see :func:`robot_model_dirs`),
    absolute, or relative to ``base_dir``."""
    if not path.startswith("package://"):
        p = Path(path)
        return p if p.is_absolute() else base_dir / p
    relative = path.removeprefix("package://")
    for d in robot_model_dirs():
        if (d / relative).is_file():
            return d / relative
    searched = [str(d) for d in robot_model_dirs() if d.is_dir()] or "no robot folder"
    raise FileNotFoundError(
        f"URDF '{path}' not found in {searched}; "
        "install the robot models with pip install 'coopmpc[robots]' (example-robot-data) or add "
        "the package's parent folder to ROS_PACKAGE_PATH"
    )


class UrdfError(ValueError):
    """A URDF file could not be read; the message names the file and what is wrong."""


def _urdf_root(path: str | Path) -> ET.Element:
    """The parsed ``<robot>`` element of a URDF, or :class:`UrdfError` naming the file."""
    path = Path(path)
    if path.is_dir():
        raise UrdfError(f"URDF {path} is a folder, not a URDF file")
    if not path.is_file():
        raise UrdfError(f"URDF {path} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise UrdfError(f"URDF {path} is not valid XML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UrdfError(f"URDF {path} cannot be read: {e}") from None
    if root.tag != "robot":
        raise UrdfError(f"URDF {path} has <{root.tag}> at its root, not <robot>: not a URDF file")
    return root


def urdf_links(path: str | Path) -> dict[str, Link]:
    """Every link of a URDF with its mass, centre of mass and inertia (rotated into the link frame)."""
    try:
        return _urdf_links(_urdf_root(path))
    except (AttributeError, KeyError, TypeError, ValueError) as e:
        if isinstance(e, UrdfError):
            raise
        raise UrdfError(f"URDF {path}: a <link>'s <inertial> is incomplete or malformed ({e!r})") from None


def _urdf_links(tree: ET.Element) -> dict[str, Link]:
    links: dict[str, Link] = {}
    for el in tree.findall("link"):
        inertial = el.find("inertial")
        if inertial is None:
            links[el.get("name")] = Link(el.get("name"))
            continue
        origin = inertial.find("origin")
        xyz = _floats(origin.get("xyz") if origin is not None else None)
        rpy = _floats(origin.get("rpy") if origin is not None else None)
        i = inertial.find("inertia").attrib
        I = np.array(
            [
                [float(i["ixx"]), float(i.get("ixy", 0)), float(i.get("ixz", 0))],
                [float(i.get("ixy", 0)), float(i["iyy"]), float(i.get("iyz", 0))],
                [float(i.get("ixz", 0)), float(i.get("iyz", 0)), float(i["izz"])],
            ]
        )
        R = np.array(rpy_to_rotation(ca.DM(rpy)))
        mass = float(inertial.find("mass").get("value"))
        links[el.get("name")] = Link(el.get("name"), mass, xyz, tuple(map(tuple, R @ I @ R.T)))
    return links


def urdf_joints(path: str | Path, root_link: str, tip_link: str) -> list[Joint]:
    """Joints of the URDF chain from ``root_link`` to ``tip_link``, with masses and inertias.

    Inertias are rotated into the link frame; fixed joints are kept (they carry
    transforms and masses); ``continuous`` joints become unbounded revolute joints.
    The root link's own inertia is not part of the chain (see :func:`urdf_links`).
    """
    tree = _urdf_root(path)
    links = urdf_links(path)
    try:
        return _urdf_chain(path, tree, links, root_link, tip_link)
    except (AttributeError, KeyError, TypeError, ValueError) as e:
        if isinstance(e, UrdfError):
            raise
        raise UrdfError(f"URDF {path}: a <joint> on the chain is incomplete or malformed ({e!r})") from None


def _urdf_chain(
    path: str | Path, tree: ET.Element, links: dict[str, Link], root_link: str, tip_link: str
) -> list[Joint]:
    by_child = {el.find("child").get("link"): el for el in tree.findall("joint")}
    path_joints = []
    link = tip_link
    while link != root_link:
        if link not in by_child:
            raise UrdfError(f"URDF {path}: link '{tip_link}' is not below '{root_link}'")
        el = by_child[link]
        path_joints.append(el)
        link = el.find("parent").get("link")
    joints = []
    for el in reversed(path_joints):
        kind = el.get("type")
        kind = {"continuous": "revolute"}.get(kind, kind)
        if kind not in ("revolute", "prismatic", "fixed"):
            raise UrdfError(f"URDF {path}: joint '{el.get('name')}' of type {kind} is not supported")
        origin = el.find("origin")
        axis = el.find("axis")
        limit = el.find("limit")
        lower = upper = velocity = None
        if limit is not None and el.get("type") != "continuous":
            lower = float(limit.get("lower")) if limit.get("lower") is not None else None
            upper = float(limit.get("upper")) if limit.get("upper") is not None else None
        if limit is not None and limit.get("velocity") is not None:
            velocity = float(limit.get("velocity"))
        joints.append(
            Joint(
                name=el.get("name"),
                kind=kind,
                child=links[el.find("child").get("link")],
                axis=_floats(axis.get("xyz")) if axis is not None else (1.0, 0.0, 0.0),
                origin_xyz=_floats(origin.get("xyz") if origin is not None else None),
                origin_rpy=_floats(origin.get("rpy") if origin is not None else None),
                lower=lower,
                upper=upper,
                velocity=velocity,
            )
        )
    return joints
