"""The grasped object: Newton-Euler model of eq. (object dynamics).

The object's pose is ``x_O = [p_O, eta_O]`` (x-y-z Euler angles) and its velocity
``v_O = [p_O_dot, omega_O]`` (world-frame angular velocity), both 6-vectors here;
reduced task spaces select rows and columns (see :mod:`coopmpc.system`).

The paper places the object frame at the centre of mass. Here the centre of mass
may sit at ``com`` in the object frame (a load known only roughly): with
``r = R_O com`` the wrench about the frame origin is that of a body whose mass is
off its reference point. With ``com = 0`` every expression reduces to the paper's.

The inertial parameters (mass, centre of mass, inertia) and a constant external wrench
on the object (force and moment about the object frame's origin, world axes: a push, a
wind, an unmodelled load) may be numbers or CasADi symbols: the optimal control problem
takes them as runtime parameters (:data:`OBJECT_PARAMETERS`), so an estimated load or
disturbance needs no new code, and a plant can differ from the model in them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from coopmpc.geometry import ellipsoid_in_frame, euler_rate_jacobian, euler_to_rotation, skew
from coopmpc.robots import GRAVITY

#: Layout of the object's parameter vector theta (16 entries): inertial parameters, then the
#: external wrench on the object (world axes, moment about the object frame's origin).
OBJECT_PARAMETERS = (
    "mass", "com_x", "com_y", "com_z", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz",
    "wrench_fx", "wrench_fy", "wrench_fz", "wrench_mx", "wrench_my", "wrench_mz",
)  # fmt: skip


@dataclass(frozen=True)
class Body:
    """An ellipsoid rigidly attached to a frame: centre and shape matrix in that frame."""

    frame: str
    center: tuple[float, float, float]
    shape: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class RigidObject:
    """Mass, inertia about the centre of mass (object frame), bounding ellipsoid, centre of mass,
    and an external wrench on it (world axes, moment about the frame origin; default none).

    ``mass``, ``inertia``, ``com`` and ``wrench`` may be numbers or CasADi symbols (see
    :meth:`symbolic`).
    """

    mass: Any
    inertia: Any
    body: Body
    gravity: tuple[float, float, float] = tuple(GRAVITY)
    com: Any = (0.0, 0.0, 0.0)
    wrench: Any = (0.0,) * 6

    def parameters(self) -> np.ndarray:
        """theta = [mass, com, Ixx, Iyy, Izz, Ixy, Ixz, Iyz, wrench] of a numeric object."""
        I = np.asarray(self.inertia, float)
        inertial = [self.mass, *np.ravel(self.com), I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        return np.array([*inertial, *np.ravel(self.wrench)], float)

    def symbolic(self, theta: ca.SX) -> RigidObject:
        """The same object with its parameters taken from the symbols theta (16)."""
        return RigidObject(
            theta[0], inertia_matrix(theta[4:10]), self.body, self.gravity, theta[1:4], theta[10:16]
        )


def inertia_matrix(entries: Any) -> Any:
    """The symmetric 3x3 inertia from [Ixx, Iyy, Izz, Ixy, Ixz, Iyz]."""
    xx, yy, zz, xy, xz, yz = (entries[k] for k in range(6))
    return ca.vertcat(ca.horzcat(xx, xy, xz), ca.horzcat(xy, yy, yz), ca.horzcat(xz, yz, zz))


def _matrix(value: Any) -> Any:
    return value if isinstance(value, (ca.SX, ca.MX, ca.DM)) else ca.DM(np.array(value, dtype=float))


def object_representation_jacobian(eta: ca.SX) -> ca.SX:
    """J_{O_r}(x_O) = diag(I_3, J(eta_O)): v_O = J_{O_r} x_O_dot (eq. object dynamics_1)."""
    return ca.diagcat(ca.DM.eye(3), euler_rate_jacobian(eta))


def object_dynamics(obj: RigidObject, eta: ca.SX, omega: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """M_O, C_O, g_O of eq. (object dynamics_2) in world coordinates, about the object frame.

    With ``r = R com`` and ``I_c = R I R^T``:
    ``M_O = [[m I_3, -m S(r)], [m S(r), I_c - m S(r)^2]]``,
    ``C_O = [[0, -m S(r_dot)], [0, S(omega) I_c - m S(r) S(r_dot)]]`` (``r_dot = omega x r``),
    ``g_O = [-m gravity; -m r x gravity] - wrench`` (the external wrench acts like a negative
    weight); ``M_O_dot - 2 C_O`` is skew-symmetric.
    For ``com = 0`` these are the paper's ``diag(m I_3, R I R^T)``, ``diag(0, S(omega) R I R^T)``.
    """
    R = euler_to_rotation(eta)
    m = obj.mass
    I_world = R @ _matrix(obj.inertia) @ R.T
    r = R @ _matrix(obj.com)
    S_r = skew(r)
    S_rdot = skew(ca.cross(omega, r))
    gravity = ca.DM(obj.gravity)
    M = ca.blockcat([[m * ca.DM.eye(3), -m * S_r], [m * S_r, I_world - m * S_r @ S_r]])
    C = ca.blockcat(
        [[ca.DM.zeros(3, 3), -m * S_rdot], [ca.DM.zeros(3, 3), skew(omega) @ I_world - m * S_r @ S_rdot]]
    )
    g = ca.vertcat(-m * gravity, -m * ca.cross(r, gravity)) - _matrix(obj.wrench)
    return M, C, g


def object_ellipsoid(obj: RigidObject, p: ca.SX, eta: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Centre and shape matrix of the object's bounding ellipsoid C_O(x_O)."""
    return ellipsoid_in_frame(p, euler_to_rotation(eta), obj.body.center, obj.body.shape)


def object_energy(obj: RigidObject, p: ca.SX, eta: ca.SX, v: ca.SX) -> ca.SX:
    """Kinetic plus potential energy of the object (the external wrench, not conservative,
    is left out: its power v^T wrench adds to the input's)."""
    M, _, _ = object_dynamics(obj, eta, v[3:])
    c = p + euler_to_rotation(eta) @ _matrix(obj.com)
    return 0.5 * v.T @ M @ v - obj.mass * ca.dot(ca.DM(obj.gravity), c)
