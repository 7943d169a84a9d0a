"""Rotations, Euler angles and their rate Jacobian, skew matrices and ellipsoids (coopmpc.geometry).

Every check is a property that must hold (orthogonality, inverse maps, derivatives
against finite differences, agreement with scipy's independent rotation code, exact
distances of spheres, distances against a generic optimiser), never a stored number.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from coopmpc.geometry import (
    ellipsoid_in_frame,
    ellipsoid_shape,
    ellipsoid_signed_distance,
    euler_rate_jacobian,
    euler_to_rotation,
    rot_axis,
    rot_x,
    rot_y,
    rot_z,
    rotation_error,
    rotation_to_euler,
    rpy_to_rotation,
    skew,
    vee,
)


def num(expr) -> np.ndarray:
    """A numeric casadi result as a numpy array."""
    return np.array(ca.DM(expr))


def random_eta(rng: np.random.Generator, margin: float = 0.05) -> np.ndarray:
    """x-y-z Euler angles with theta inside (-pi/2, pi/2) by ``margin``."""
    return np.array(
        [
            rng.uniform(-np.pi, np.pi),
            rng.uniform(-np.pi / 2 + margin, np.pi / 2 - margin),
            rng.uniform(-np.pi, np.pi),
        ]
    )


# ----------------------------------------------------------------------------- skew, elementary rotations


def test_skew_is_cross_product_and_vee_inverts_it(rng):
    for _ in range(10):
        a, b = rng.normal(size=3), rng.normal(size=3)
        S = num(skew(a))
        np.testing.assert_allclose(S, -S.T, atol=0)
        np.testing.assert_allclose(S @ b, np.cross(a, b), atol=1e-14)
        np.testing.assert_allclose(num(vee(ca.DM(S))).ravel(), a, atol=1e-15)


@pytest.mark.parametrize("rot, axis", [(rot_x, 0), (rot_y, 1), (rot_z, 2)])
def test_elementary_rotations_are_rotations_about_their_axis(rng, rot, axis):
    for a in rng.uniform(-np.pi, np.pi, 5):
        R = num(rot(a))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(R, Rotation.from_rotvec(a * np.eye(3)[axis]).as_matrix(), atol=1e-14)


def test_rot_axis_is_rodrigues(rng):
    for _ in range(10):
        k = rng.normal(size=3)
        a = rng.uniform(-np.pi, np.pi)
        expected = Rotation.from_rotvec(a * k / np.linalg.norm(k)).as_matrix()
        np.testing.assert_allclose(num(rot_axis(k, a)), expected, atol=1e-14)


# ----------------------------------------------------------------------------- Euler angles


def test_euler_to_rotation_is_intrinsic_xyz(rng):
    """R(eta) = Rx(phi) Ry(theta) Rz(psi) (paper, section 2): scipy's intrinsic 'XYZ'."""
    for _ in range(10):
        eta = random_eta(rng)
        R = num(euler_to_rotation(eta))
        np.testing.assert_allclose(R, Rotation.from_euler("XYZ", eta).as_matrix(), atol=1e-14)
        np.testing.assert_allclose(R, num(rot_x(eta[0]) @ rot_y(eta[1]) @ rot_z(eta[2])), atol=1e-15)


def test_rpy_to_rotation_is_urdf_fixed_axis_rpy(rng):
    for _ in range(10):
        rpy = random_eta(rng)
        np.testing.assert_allclose(
            num(rpy_to_rotation(rpy)), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-14
        )


def test_rotation_to_euler_inverts_euler_to_rotation(rng):
    """For theta in (-pi/2, pi/2) and phi, psi in (-pi, pi) the angles are recovered."""
    for _ in range(50):
        eta = random_eta(rng, margin=1e-3)
        back = num(rotation_to_euler(euler_to_rotation(eta))).ravel()
        np.testing.assert_allclose(back, eta, atol=1e-9)


def test_euler_to_rotation_of_rotation_to_euler_is_identity_map(rng):
    """Every rotation matrix (away from theta = +-pi/2) has angles reproducing it."""
    for R in Rotation.random(20, random_state=np.random.RandomState(3)).as_matrix():
        eta = num(rotation_to_euler(ca.DM(R))).ravel()
        assert -np.pi / 2 <= eta[1] <= np.pi / 2
        np.testing.assert_allclose(num(euler_to_rotation(eta)), R, atol=1e-12)


def test_euler_rate_jacobian_against_finite_differences_of_R(rng):
    """omega = J(eta) eta_dot with S(omega) = R_dot R^T, R_dot by central differences."""
    h = 1e-6
    for _ in range(20):
        eta = random_eta(rng)
        eta_dot = rng.normal(size=3)
        R = num(euler_to_rotation(eta))
        R_dot = (num(euler_to_rotation(eta + h * eta_dot)) - num(euler_to_rotation(eta - h * eta_dot))) / (
            2 * h
        )
        W = R_dot @ R.T
        np.testing.assert_allclose(W, -W.T, atol=1e-8)  # R_dot R^T is skew: R stays orthogonal
        omega_fd = np.array([W[2, 1], W[0, 2], W[1, 0]])
        omega = num(euler_rate_jacobian(eta)) @ eta_dot
        np.testing.assert_allclose(omega, omega_fd, atol=1e-8)


def test_euler_rate_jacobian_matches_paper_and_is_singular_at_theta_pi_2(rng):
    """The paper's J_B: det J = cos(theta), so it is singular exactly at theta = +-pi/2."""
    for _ in range(10):
        eta = random_eta(rng)
        assert np.linalg.det(num(euler_rate_jacobian(eta))) == pytest.approx(np.cos(eta[1]), abs=1e-14)
    for theta in (np.pi / 2, -np.pi / 2):
        J = num(euler_rate_jacobian([0.3, theta, -0.2]))
        assert np.linalg.matrix_rank(J, tol=1e-12) == 2


def test_rotation_error_is_sin_angle_times_axis(rng):
    for _ in range(10):
        R_t = Rotation.random(random_state=np.random.RandomState(int(rng.integers(1 << 30)))).as_matrix()
        k = rng.normal(size=3)
        k /= np.linalg.norm(k)
        a = rng.uniform(-3, 3)
        R_a = Rotation.from_rotvec(a * k).as_matrix() @ R_t
        np.testing.assert_allclose(num(rotation_error(ca.DM(R_t), ca.DM(R_t))).ravel(), 0, atol=1e-15)
        np.testing.assert_allclose(
            num(rotation_error(ca.DM(R_a), ca.DM(R_t))).ravel(), np.sin(a) * k, atol=1e-13
        )


# ----------------------------------------------------------------------------- ellipsoids


def random_ellipsoid(rng: np.random.Generator, lo: float = 0.1, hi: float = 1.5):
    """Semi-axes, principal rotation, shape matrix P and the map L (x = c + L s, |s| <= 1)."""
    axes = rng.uniform(lo, hi, 3)
    R = Rotation.random(random_state=np.random.RandomState(int(rng.integers(1 << 30)))).as_matrix()
    return axes, R, ellipsoid_shape(axes, R), R @ np.diag(axes)


def test_ellipsoid_shape_puts_semi_axis_tips_on_the_surface(rng):
    for _ in range(5):
        axes, R, P, _ = random_ellipsoid(rng)
        np.testing.assert_allclose(P, P.T, atol=1e-14)
        np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(P)), np.sort(axes**-2.0), rtol=1e-12)
        for k in range(3):
            tip = axes[k] * R[:, k]
            assert tip @ P @ tip == pytest.approx(1.0, abs=1e-12)


def test_ellipsoid_in_frame_moves_points_rigidly(rng):
    """A point on the local surface, mapped by the frame, is on the world ellipsoid."""
    _, _, P_local, L = random_ellipsoid(rng)
    c_local = rng.normal(size=3)
    p = rng.normal(size=3)
    R = Rotation.from_euler("XYZ", random_eta(rng)).as_matrix()
    c, P = (num(v) for v in ellipsoid_in_frame(ca.DM(p), ca.DM(R), c_local, P_local))
    s = rng.normal(size=(3, 20))
    s /= np.linalg.norm(s, axis=0)
    world = p[:, None] + R @ (c_local[:, None] + L @ s)
    d = world - c
    np.testing.assert_allclose(np.einsum("ik,ij,jk->k", d, P, d), 1.0, atol=1e-12)


def test_signed_distance_of_spheres_is_exact(rng):
    """For spheres the signed distance is |c_b - c_a| - r_a - r_b, disjoint or overlapping."""
    n = 40
    r_a, r_b = rng.uniform(0.1, 2.0, n), rng.uniform(0.1, 2.0, n)
    c_a = rng.normal(size=(n, 3))
    u = rng.normal(size=(n, 3))
    c_b = c_a + rng.uniform(0.0, 2 * (r_a + r_b))[:, None] * u / np.linalg.norm(u, axis=1, keepdims=True)
    P_a = np.eye(3) / r_a[:, None, None] ** 2
    P_b = np.eye(3) / r_b[:, None, None] ** 2
    d = ellipsoid_signed_distance(c_a, P_a, c_b, P_b)
    np.testing.assert_allclose(d, np.linalg.norm(c_b - c_a, axis=1) - r_a - r_b, atol=1e-9)
    assert (d < 0).any() and (d > 0).any()
    # concentric spheres: minus the sum of the radii
    assert ellipsoid_signed_distance(np.zeros(3), np.eye(3), np.zeros(3), np.eye(3) / 4) == pytest.approx(
        -3.0
    )


def surface_points(c: np.ndarray, L: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points spread over the surface of the ellipsoid c + L S^2."""
    s = rng.normal(size=(3, n))
    s /= np.linalg.norm(s, axis=0)
    return c[:, None] + L @ s


def inside(points: np.ndarray, c: np.ndarray, P: np.ndarray) -> np.ndarray:
    d = points - c[:, None]
    return np.einsum("ik,ij,jk->k", d, P, d) < 1.0


def test_signed_distance_sign_agrees_with_brute_force_overlap(rng):
    """Negative iff the ellipsoids overlap, which dense surface samples reveal.

    Two convex bodies overlap iff a boundary point of one lies inside the other (or one
    contains the other, when its whole boundary lies inside). Pairs within 0.02 of touching
    are skipped: sampling cannot decide them.
    """
    n = 200
    A = [random_ellipsoid(rng, 0.2, 1.2) for _ in range(n)]
    B = [random_ellipsoid(rng, 0.2, 1.2) for _ in range(n)]
    c_a = rng.normal(size=(n, 3))
    c_b = c_a + rng.uniform(-2.0, 2.0, (n, 3))
    d = ellipsoid_signed_distance(c_a, np.stack([e[2] for e in A]), c_b, np.stack([e[2] for e in B]))
    tested = {True: 0, False: 0}
    for k in range(n):
        if abs(d[k]) < 0.02:
            continue
        overlap = bool(
            inside(surface_points(c_a[k], A[k][3], 20000, rng), c_b[k], B[k][2]).any()
            or inside(surface_points(c_b[k], B[k][3], 20000, rng), c_a[k], A[k][2]).any()
        )
        assert (d[k] < 0) == overlap, f"signed distance {d[k]:.4f} but brute-force overlap is {overlap}"
        tested[overlap] += 1
    assert tested[True] >= 20 and tested[False] >= 20, tested


def euclidean_distance(c_a, L_a, c_b, L_b, rng, starts: int = 4) -> float:
    """min ||x - y|| over x in A, y in B by scipy's SLSQP from several starts (x = c + L s)."""

    def obj(z):
        d = c_a + L_a @ z[:3] - c_b - L_b @ z[3:]
        return d @ d

    def grad(z):
        d = c_a + L_a @ z[:3] - c_b - L_b @ z[3:]
        return np.concatenate([2 * L_a.T @ d, -2 * L_b.T @ d])

    cons = [
        {"type": "ineq", "fun": lambda z: 1 - z[:3] @ z[:3], "jac": lambda z: np.r_[-2 * z[:3], np.zeros(3)]},
        {"type": "ineq", "fun": lambda z: 1 - z[3:] @ z[3:], "jac": lambda z: np.r_[np.zeros(3), -2 * z[3:]]},
    ]
    best = np.inf
    for _ in range(starts):
        res = minimize(
            obj,
            0.3 * rng.normal(size=6),
            jac=grad,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-15, "maxiter": 1000},
        )
        feasible = max(res.x[:3] @ res.x[:3], res.x[3:] @ res.x[3:]) <= 1 + 1e-10
        if feasible:
            best = min(best, res.fun)
    return float(np.sqrt(best))


def test_signed_distance_of_disjoint_ellipsoids_is_the_euclidean_distance(rng):
    """Disjoint, elongated and rotated ellipsoids: equal to a generic optimiser's distance."""
    n = 40
    A = [random_ellipsoid(rng, 0.05, 2.0) for _ in range(n)]
    B = [random_ellipsoid(rng, 0.05, 2.0) for _ in range(n)]
    c_a = rng.normal(size=(n, 3))
    u = rng.normal(size=(n, 3))
    reach = np.array([a[0].max() + b[0].max() for a, b in zip(A, B, strict=True)])
    reach += rng.uniform(0.005, 0.5, n)
    c_b = c_a + reach[:, None] * u / np.linalg.norm(u, axis=1, keepdims=True)  # disjoint bounding spheres
    d = ellipsoid_signed_distance(c_a, np.stack([e[2] for e in A]), c_b, np.stack([e[2] for e in B]))
    for k in range(n):
        assert d[k] > 0
        assert d[k] == pytest.approx(euclidean_distance(c_a[k], A[k][3], c_b[k], B[k][3], rng), abs=1e-6)


def test_signed_distance_is_batched_over_leading_axes(rng):
    pairs = [(random_ellipsoid(rng), random_ellipsoid(rng), rng.normal(size=3) * 2) for _ in range(6)]
    c_a = np.zeros((2, 3, 3))
    c_b = np.stack([p[2] for p in pairs]).reshape(2, 3, 3)
    P_a = np.stack([p[0][2] for p in pairs]).reshape(2, 3, 3, 3)
    P_b = np.stack([p[1][2] for p in pairs]).reshape(2, 3, 3, 3)
    batched = ellipsoid_signed_distance(c_a, P_a, c_b, P_b)
    assert batched.shape == (2, 3)
    single = [ellipsoid_signed_distance(np.zeros(3), a[2], c, b[2]) for a, b, c in pairs]
    np.testing.assert_allclose(batched.ravel(), single, atol=1e-12)
