"""The grasped object: Newton-Euler model of eq. (object dynamics).

The object's pose is ``x_O = [p_O, eta_O]`` (x-y-z Euler angles) and its velocity
``v_O = [p_O_dot, omega_O]`` (world-frame angular velocity), both 6-vectors here;
reduced task spaces select rows and columns (see :mod:`coopmpc.system`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from coopmpc.geometry import ellipsoid_in_frame, euler_rate_jacobian, euler_to_rotation, skew
from coopmpc.robots import GRAVITY


@dataclass(frozen=True)
class Body:
    """An ellipsoid rigidly attached to a frame: centre and shape matrix in that frame."""

    frame: str
    center: tuple[float, float, float]
    shape: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class RigidObject:
    """Mass, inertia about the centre of mass (body frame) and bounding ellipsoid."""

    mass: float
    inertia: tuple[tuple[float, ...], ...]
    body: Body
    gravity: tuple[float, float, float] = tuple(GRAVITY)


def object_representation_jacobian(eta: ca.SX) -> ca.SX:
    """J_{O_r}(x_O) = diag(I_3, J(eta_O)): v_O = J_{O_r} x_O_dot (eq. object dynamics_1)."""
    return ca.diagcat(ca.DM.eye(3), euler_rate_jacobian(eta))


def object_dynamics(obj: RigidObject, eta: ca.SX, omega: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """M_O, C_O, g_O of eq. (object dynamics_2) in world coordinates.

    ``M_O = diag(m I_3, R I R^T)``, ``C_O = diag(0, S(omega) R I R^T)``,
    ``g_O = [-m gravity; 0]``; ``M_O_dot - 2 C_O`` is skew-symmetric.
    """
    R = euler_to_rotation(eta)
    I_world = R @ ca.DM(np.array(obj.inertia, dtype=float)) @ R.T
    M = ca.diagcat(obj.mass * ca.DM.eye(3), I_world)
    C = ca.diagcat(ca.DM.zeros(3, 3), skew(omega) @ I_world)
    g = ca.vertcat(-obj.mass * ca.DM(obj.gravity), ca.DM.zeros(3))
    return M, C, g


def object_ellipsoid(obj: RigidObject, p: ca.SX, eta: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Centre and shape matrix of the object's bounding ellipsoid C_O(x_O)."""
    return ellipsoid_in_frame(p, euler_to_rotation(eta), obj.body.center, obj.body.shape)


def object_energy(obj: RigidObject, p: ca.SX, eta: ca.SX, v: ca.SX) -> ca.SX:
    """Kinetic plus potential energy of the object."""
    M, _, _ = object_dynamics(obj, eta, v[3:])
    return 0.5 * v.T @ M @ v - obj.mass * ca.dot(ca.DM(obj.gravity), p)
