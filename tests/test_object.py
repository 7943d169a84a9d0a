"""The grasped object's Newton-Euler model (coopmpc.object).

Properties: M_O is symmetric positive definite, M_O_dot - 2 C_O is skew-symmetric,
C_O v is the gyroscopic term (the rate of change of momentum), g_O is the weight,
v = J_{O_r} x_dot, the energy's rate is the power of the applied wrench, and a free
rigid body conserves its world angular momentum and kinetic energy.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from helpers import assert_skew, assert_spd, time_derivative
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from coopmpc.geometry import euler_rate_jacobian, euler_to_rotation
from coopmpc.object import (
    Body,
    RigidObject,
    object_dynamics,
    object_ellipsoid,
    object_energy,
    object_representation_jacobian,
)


def make_object(rng: np.random.Generator, gravity=(0.0, 0.0, -9.81)) -> RigidObject:
    """A box-like body of random size and mass, principal axes rotated in the body frame."""
    mass = float(rng.uniform(0.2, 3.0))
    a, b, c = rng.uniform(0.05, 0.8, 3)
    moments = mass / 3 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    R = Rotation.random(random_state=np.random.RandomState(int(rng.integers(1 << 30)))).as_matrix()
    shape = np.diag(1 / np.array([a, b, c]) ** 2)
    return RigidObject(
        mass,
        tuple(map(tuple, R @ np.diag(moments) @ R.T)),
        Body("object", (0.1, -0.2, 0.05), tuple(map(tuple, shape))),
        tuple(gravity),
    )


@pytest.fixture(scope="module")
def model():
    """Numeric functions of the object's model and their time derivatives along the motion."""
    obj = make_object(np.random.default_rng(5))
    p, eta, v, lam = ca.SX.sym("p", 3), ca.SX.sym("eta", 3), ca.SX.sym("v", 6), ca.SX.sym("lam", 6)
    M, C, g = object_dynamics(obj, eta, v[3:])
    J_Or = object_representation_jacobian(eta)
    x_dot = ca.solve(J_Or, v)  # eq. (object dynamics_1): pose rates from the velocity
    pose = ca.vertcat(p, eta)
    v_dot = ca.solve(M, lam - C @ v - g)  # eq. (object dynamics_2)
    E = object_energy(obj, p, eta, v)
    state = ca.vertcat(pose, v)
    rate = ca.vertcat(x_dot, v_dot)
    fn = ca.Function(
        "object",
        [p, eta, v, lam],
        [
            M,
            C,
            g,
            time_derivative(M, pose, x_dot),
            J_Or,
            ca.jtimes(E, state, rate),
            time_derivative(M @ v, pose, x_dot),
        ],
    )
    return obj, fn


def random_args(rng: np.random.Generator):
    eta = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.3, 1.3), rng.uniform(-np.pi, np.pi)])
    return rng.normal(size=3), eta, rng.normal(size=6), rng.normal(size=6) * 5


def test_inertia_is_spd_and_rotates_with_the_body(model, rng):
    obj, fn = model
    for _ in range(10):
        p, eta, v, lam = random_args(rng)
        M = np.array(fn(p, eta, v, lam)[0])
        assert_spd(M, "M_O")
        np.testing.assert_allclose(M[:3, :3], obj.mass * np.eye(3), atol=1e-14)
        R = np.array(ca.DM(euler_to_rotation(eta)))
        I_world = M[3:, 3:]
        # same principal moments as the body-frame inertia
        np.testing.assert_allclose(
            np.linalg.eigvalsh(I_world), np.linalg.eigvalsh(np.array(obj.inertia)), rtol=1e-12
        )
        np.testing.assert_allclose(R.T @ I_world @ R, np.array(obj.inertia), atol=1e-13)


def test_M_dot_minus_2C_is_skew_symmetric(model, rng):
    """M_O_dot along eta_dot = J(eta)^-1 omega: the Coriolis matrix is the skew-symmetric choice."""
    _, fn = model
    for _ in range(10):
        _, C, _, M_dot, *_ = (np.array(x) for x in fn(*random_args(rng)))
        assert_skew(M_dot - 2 * C, 1e-12, "M_O_dot - 2 C_O")


def test_coriolis_is_the_rate_of_change_of_momentum(model, rng):
    """d/dt (M_O v) = M_O v_dot + C_O v: C_O v = M_O_dot v = [0; omega x (I omega)] (Euler's equations)."""
    _, fn = model
    for _ in range(10):
        p, eta, v, lam = random_args(rng)
        M, C, _, _, _, _, Mdot_v = (np.array(x) for x in fn(p, eta, v, lam))
        np.testing.assert_allclose(C @ v, Mdot_v.ravel(), atol=1e-12)
        w = v[3:]
        np.testing.assert_allclose((C @ v)[3:], np.cross(w, M[3:, 3:] @ w), atol=1e-12)
        np.testing.assert_allclose((C @ v)[:3], 0, atol=0)


def test_gravity_term_is_the_weight(model, rng):
    obj, fn = model
    g = np.array(fn(*random_args(rng))[2]).ravel()
    np.testing.assert_allclose(g, np.r_[-obj.mass * np.array(obj.gravity), 0, 0, 0], atol=0)


def test_representation_jacobian_maps_pose_rates_to_velocity(model, rng):
    """v_O = J_{O_r} x_O_dot: linear part the identity, angular part omega from S(omega) = R_dot R^T."""
    _, fn = model
    h = 1e-6
    for _ in range(10):
        p, eta, v, lam = random_args(rng)
        J_Or = np.array(fn(p, eta, v, lam)[4])
        x_dot = rng.normal(size=6)
        vel = J_Or @ x_dot
        np.testing.assert_allclose(vel[:3], x_dot[:3], atol=0)
        R = np.array(ca.DM(euler_to_rotation(eta)))
        dR = (
            np.array(ca.DM(euler_to_rotation(eta + h * x_dot[3:])))
            - np.array(ca.DM(euler_to_rotation(eta - h * x_dot[3:])))
        ) / (2 * h)
        W = dR @ R.T
        np.testing.assert_allclose(vel[3:], [W[2, 1], W[0, 2], W[1, 0]], atol=1e-8)
        np.testing.assert_allclose(J_Or[3:, 3:], np.array(ca.DM(euler_rate_jacobian(eta))), atol=0)


def test_energy_rate_is_the_power_of_the_applied_wrench(model, rng):
    """d/dt (kinetic + potential) = v^T lambda_O along the Newton-Euler dynamics."""
    _, fn = model
    for _ in range(10):
        p, eta, v, lam = random_args(rng)
        dE = float(fn(p, eta, v, lam)[5])
        assert dE == pytest.approx(v @ lam, abs=1e-10)


def test_free_body_conserves_angular_momentum_and_energy(rng):
    """No wrench, no gravity: world angular momentum I_w omega and kinetic energy are constant."""
    obj = make_object(rng, gravity=(0.0, 0.0, 0.0))
    eta, omega = ca.SX.sym("eta", 3), ca.SX.sym("omega", 3)
    M, C, _ = object_dynamics(obj, eta, omega)
    I_w, C_w = M[3:, 3:], C[3:, 3:]
    rhs = ca.Function(
        "rhs",
        [eta, omega],
        [ca.vertcat(ca.solve(euler_rate_jacobian(eta), omega), -ca.solve(I_w, C_w @ omega))],
    )
    inv = ca.Function("inv", [eta, omega], [I_w @ omega, 0.5 * omega.T @ I_w @ omega])
    y0 = np.r_[0.3, -0.2, 0.5, rng.normal(size=3) * 0.3]
    sol = solve_ivp(
        lambda t, y: np.array(rhs(y[:3], y[3:])).ravel(),
        (0, 3),
        y0,
        method="DOP853",
        rtol=1e-11,
        atol=1e-12,
        t_eval=np.linspace(0, 3, 31),
    )
    assert sol.success
    assert np.abs(sol.y[1]).max() < 1.4  # away from the representation singularity
    L0, T0 = (np.array(x).ravel() for x in inv(y0[:3], y0[3:]))
    for y in sol.y.T:
        L, T = (np.array(x).ravel() for x in inv(y[:3], y[3:]))
        np.testing.assert_allclose(L, L0, atol=1e-9)
        np.testing.assert_allclose(T, T0, atol=1e-9)


def test_bounding_ellipsoid_moves_with_the_object(rng):
    """A surface point given in the object frame stays on the world ellipsoid C_O(x_O)."""
    obj = make_object(rng)
    p, eta = rng.normal(size=3), np.array([0.4, -0.7, 2.0])
    c, P = (np.array(ca.DM(x)) for x in object_ellipsoid(obj, ca.DM(p), ca.DM(eta)))
    R = np.array(ca.DM(euler_to_rotation(eta)))
    L = np.linalg.cholesky(np.linalg.inv(np.array(obj.body.shape)))  # local x = c + L s, |s| = 1
    s = rng.normal(size=(3, 10))
    s /= np.linalg.norm(s, axis=0)
    world = p[:, None] + R @ (np.array(obj.body.center)[:, None] + L @ s)
    np.testing.assert_allclose(c.ravel(), p + R @ np.array(obj.body.center), atol=1e-14)
    d = world - c
    np.testing.assert_allclose(np.einsum("ik,ij,jk->k", d, P, d), 1.0, atol=1e-12)


# ----------------------------------------------------------------------------- centre of mass off the frame


@pytest.fixture(scope="module")
def offset_model():
    """The same functions for an object whose centre of mass is off its frame origin."""
    rng = np.random.default_rng(11)
    base = make_object(rng)
    obj = RigidObject(base.mass, base.inertia, base.body, base.gravity, tuple(rng.uniform(-0.3, 0.3, 3)))
    p, eta, v, lam = ca.SX.sym("p", 3), ca.SX.sym("eta", 3), ca.SX.sym("v", 6), ca.SX.sym("lam", 6)
    M, C, g = object_dynamics(obj, eta, v[3:])
    x_dot = ca.solve(object_representation_jacobian(eta), v)
    pose, state = ca.vertcat(p, eta), ca.vertcat(p, eta, v)
    v_dot = ca.solve(M, lam - C @ v - g)
    E = object_energy(obj, p, eta, v)
    fn = ca.Function(
        "offset",
        [p, eta, v, lam],
        [M, C, g, time_derivative(M, pose, x_dot), ca.jtimes(E, state, ca.vertcat(x_dot, v_dot)), v_dot],
    )
    return obj, fn


def test_offset_load_keeps_the_model_properties(offset_model, rng):
    """M_O SPD, M_O_dot - 2 C_O skew and dE/dt = v^T lambda with the centre of mass off the frame."""
    obj, fn = offset_model
    for _ in range(10):
        p, eta, v, lam = random_args(rng)
        M, C, _, M_dot, dE, _ = (np.array(x) for x in fn(p, eta, v, lam))
        assert_spd(M, "M_O")
        assert_skew(M_dot - 2 * C, 1e-12, "M_O_dot - 2 C_O")
        assert dE.item() == pytest.approx(v @ lam, abs=1e-10)


def test_offset_load_obeys_newton_and_euler_about_its_centre_of_mass(offset_model, rng):
    """v_dot of the model against Newton-Euler written at the centre of mass c = p + R com:
    m a_c = f + m gravity, I_c omega_dot + omega x I_c omega = tau - r x f (tau about the frame origin)."""
    obj, fn = offset_model
    m, gravity = obj.mass, np.array(obj.gravity)
    for _ in range(10):
        p, eta, v, lam = random_args(rng)
        v_dot = np.array(fn(p, eta, v, lam)[5]).ravel()
        R = np.array(ca.DM(euler_to_rotation(eta)))
        r = R @ np.array(obj.com)
        I_c = R @ np.array(obj.inertia) @ R.T
        w, f, tau = v[3:], lam[:3], lam[3:]
        w_dot = np.linalg.solve(I_c, tau - np.cross(r, f) - np.cross(w, I_c @ w))
        a_c = f / m + gravity
        p_ddot = a_c - np.cross(w_dot, r) - np.cross(w, np.cross(w, r))
        np.testing.assert_allclose(v_dot[3:], w_dot, atol=1e-10)
        np.testing.assert_allclose(v_dot[:3], p_ddot, atol=1e-10)


def test_parameters_round_trip_through_the_symbols():
    """The model with theta as symbols, evaluated at an object's parameters, is that object's."""
    obj = make_object(np.random.default_rng(3))
    obj = RigidObject(obj.mass, obj.inertia, obj.body, obj.gravity, (0.1, -0.2, 0.05))
    theta = obj.parameters()
    eta, omega = ca.SX.sym("eta", 3), ca.SX.sym("omega", 3)
    f = ca.Function("M", [eta, omega], [object_dynamics(obj, eta, omega)[0]])
    theta_sym = ca.SX.sym("theta", 16)
    g = ca.Function("Ms", [theta_sym, eta, omega], [object_dynamics(obj.symbolic(theta_sym), eta, omega)[0]])
    e, w = np.array([0.3, -0.4, 1.1]), np.array([0.2, 0.1, -0.3])
    np.testing.assert_allclose(np.array(g(theta, e, w)), np.array(f(e, w)), atol=1e-14)
