"""Rotations, x-y-z Euler angles and their rate Jacobian, skew matrices, ellipsoids.

Every function here accepts CasADi symbols (SX/MX) or numbers alike and returns a
CasADi expression (a ``DM`` for numeric input). The convention is the paper's
(section 2): ``eta = [phi, theta, psi]`` are x-y-z Euler angles, so that
``R(eta) = Rx(phi) Ry(theta) Rz(psi)`` and the world-frame angular velocity is
``omega = J(eta) eta_dot`` with ``J`` the representation Jacobian below.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

Expr = ca.SX | ca.MX | ca.DM


def skew(a: Expr) -> Expr:
    """Skew-symmetric matrix S(a) with S(a) b = a x b (paper, section 2)."""
    a = ca.vec(a) if not isinstance(a, (list, tuple, np.ndarray)) else ca.DM(a)
    return ca.vertcat(
        ca.horzcat(0, -a[2], a[1]),
        ca.horzcat(a[2], 0, -a[0]),
        ca.horzcat(-a[1], a[0], 0),
    )


def vee(s: Expr) -> Expr:
    """Inverse of :func:`skew` for the skew part of a 3x3 matrix."""
    return 0.5 * ca.vertcat(s[2, 1] - s[1, 2], s[0, 2] - s[2, 0], s[1, 0] - s[0, 1])


def rot_x(a: Expr) -> Expr:
    """Rotation about the x axis by angle a."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


def rot_y(a: Expr) -> Expr:
    """Rotation about the y axis by angle a."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def rot_z(a: Expr) -> Expr:
    """Rotation about the z axis by angle a."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def rot_axis(axis: np.ndarray, a: Expr) -> Expr:
    """Rotation by angle a about a fixed unit axis (Rodrigues' formula)."""
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    K = ca.DM([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return ca.DM.eye(3) + ca.sin(a) * K + (1 - ca.cos(a)) * (K @ K)


def euler_to_rotation(eta: Expr) -> Expr:
    """R(eta) = Rx(phi) Ry(theta) Rz(psi) for x-y-z Euler angles eta."""
    return rot_x(eta[0]) @ rot_y(eta[1]) @ rot_z(eta[2])


def rotation_to_euler(R: Expr) -> Expr:
    """x-y-z Euler angles of a rotation matrix (inverse of :func:`euler_to_rotation`).

    theta is returned in [-pi/2, pi/2]; phi and psi in (-pi, pi].
    """
    theta = ca.asin(ca.fmin(ca.fmax(R[0, 2], -1), 1))
    phi = ca.atan2(-R[1, 2], R[2, 2])
    psi = ca.atan2(-R[0, 1], R[0, 0])
    return ca.vertcat(phi, theta, psi)


def rpy_to_rotation(rpy: Expr) -> Expr:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])


def euler_rate_jacobian(eta: Expr) -> Expr:
    """Representation Jacobian J(eta): omega = J(eta) eta_dot (paper's J_B, J_{O_r,theta}).

    Singular at theta = +-pi/2 (det J = cos(theta)).
    """
    phi, theta = eta[0], eta[1]
    return ca.vertcat(
        ca.horzcat(1, 0, ca.sin(theta)),
        ca.horzcat(0, ca.cos(phi), -ca.cos(theta) * ca.sin(phi)),
        ca.horzcat(0, ca.sin(phi), ca.cos(theta) * ca.cos(phi)),
    )


def rotation_error(R_actual: Expr, R_target: Expr) -> Expr:
    """World-frame rotation error vector; zero iff the rotations agree (for angles < pi).

    Equals sin(angle) * axis of R_actual R_target^T, a smooth residual.
    """
    return vee(R_actual @ R_target.T)


def ellipsoid_in_frame(
    p_frame: Expr, R_frame: Expr, center_local: np.ndarray, shape_local: np.ndarray
) -> tuple[Expr, Expr]:
    """Ellipsoid {p : (p - c)^T P (p - c) <= 1} rigidly attached to a moving frame.

    ``center_local`` and ``shape_local`` (the matrix P) are given in the frame;
    returns the world centre c = p + R c_local and shape P = R P_local R^T.
    """
    c = p_frame + R_frame @ ca.DM(center_local)
    P = R_frame @ ca.DM(shape_local) @ R_frame.T
    return c, P


def ellipsoid_shape(semi_axes: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """Shape matrix P of an ellipsoid with the given semi-axes (eigenvalues beta^-2)."""
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
    return R @ np.diag(1.0 / np.asarray(semi_axes, dtype=float) ** 2) @ R.T


def contact_function(d: Expr, Q_a: Expr, Q_b: Expr, lam: Expr) -> Expr:
    """Perram-Wertheim F(lambda) = lambda (1 - lambda) d^T ((1 - lambda) Q_a + lambda Q_b)^-1 d.

    For ellipsoids ``E(c, Q) = {p : (p - c)^T Q^-1 (p - c) <= 1}`` with centre
    difference ``d = c_a - c_b``, F is concave on (0, 1) and its maximum
    ``F* = max F`` is the square of the factor by which both ellipsoids must be
    scaled about their centres to touch: they are disjoint if and only if ``F* > 1``
    (Perram and Wertheim, J. Comput. Phys. 58, 1985). Any fixed lambda gives a
    lower bound of F*, i.e. a conservative test.
    """
    K = (1 - lam) * Q_a + lam * Q_b
    return lam * (1 - lam) * ca.dot(d, ca.solve(K, d))


def contact_function_maximum(
    d: Expr, Q_a: Expr, Q_b: Expr, bisections: int = 10, newton_steps: int = 2
) -> tuple[Expr, Expr]:
    """(F*, lambda*): the Perram-Wertheim contact function at its maximiser, as an expression.

    The maximiser of the concave F is bracketed by ``bisections`` halvings of [0, 1]
    on the sign of F'(lambda), then refined by ``newton_steps`` Newton steps (kept in
    the bracket). Measured over 3,000 random pairs with aspect ratios up to 100 and
    centre distances of 0.5-5 sizes, the defaults reach F* to 1e-13 relative
    (``tests/test_constraints.py``). The result is a smooth expression of d, Q_a,
    Q_b wherever the bracket does not switch, and always <= the true F*, so the test
    ``F* >= 1`` is never optimistic. Its derivative is (up to the refinement error)
    the envelope derivative dF/d(d, Q) at lambda*.
    """
    D = Q_b - Q_a

    def derivatives(lam: Expr) -> tuple[Expr, Expr]:
        K = (1 - lam) * Q_a + lam * Q_b
        y = ca.solve(K, d)
        Dy = D @ y
        s = ca.dot(d, y)
        s1 = -ca.dot(y, Dy)
        s2 = 2 * ca.dot(Dy, ca.solve(K, Dy))
        dF = (1 - 2 * lam) * s + lam * (1 - lam) * s1
        d2F = -2 * s + 2 * (1 - 2 * lam) * s1 + lam * (1 - lam) * s2
        return dF, d2F

    lo, hi = 0.0, 1.0
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        dF, _ = derivatives(mid)
        rising = dF > 0
        lo, hi = ca.if_else(rising, mid, lo), ca.if_else(rising, hi, mid)
    lam = 0.5 * (lo + hi)
    for _ in range(newton_steps):
        dF, d2F = derivatives(lam)
        lam = ca.fmin(ca.fmax(lam - dF / d2F, lo), hi)
    return contact_function(d, Q_a, Q_b, lam), lam


#: :func:`ellipsoid_signed_distance` stops an ascent when, over ``STALL_CHECK`` iterations, no
#: problem of the batch gained more than ``STALL_GAIN`` m (its iterates are then fixed to round-off).
STALL_CHECK = 25
STALL_GAIN = 1e-14


def ellipsoid_signed_distance(
    c_a: np.ndarray,
    P_a: np.ndarray,
    c_b: np.ndarray,
    P_b: np.ndarray,
    iterations: int = 400,
) -> np.ndarray:
    """Signed Euclidean distance between ellipsoids, batched over leading axes (NumPy).

    Uses the support-function dual: for convex bodies A, B,
    ``d = max_{|u|=1} u^T (c_b - c_a) - h_A(u) - h_B(-u)`` with
    ``h(u) = sqrt(u^T P^{-1} u)``. For disjoint bodies this is the exact distance;
    for overlapping bodies it is minus the penetration depth (the shortest
    translation that separates them). Solved by projected gradient ascent on the
    unit sphere from the centre-to-centre direction and its three axis-aligned
    alternatives, keeping the best, each for ``iterations`` steps at most (fewer when the
    whole batch stalls, see :data:`STALL_CHECK`). The step is adapted per problem (grown after an
    ascent step, halved and the step rejected otherwise): a fixed step oscillates
    without converging for elongated ellipsoids, whose support function is sharply
    curved near their thin directions.
    """
    c_a, c_b = np.asarray(c_a, float), np.asarray(c_b, float)
    Q_a = np.linalg.inv(np.asarray(P_a, float))
    Q_b = np.linalg.inv(np.asarray(P_b, float))
    d = c_b - c_a
    step = 0.5 / np.maximum(
        np.sqrt(np.linalg.eigvalsh(Q_a)[..., -1]) + np.sqrt(np.linalg.eigvalsh(Q_b)[..., -1]),
        1e-12,
    )

    def value_grad(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qa = np.einsum("...ij,...j->...i", Q_a, u)
        qb = np.einsum("...ij,...j->...i", Q_b, u)
        ha = np.sqrt(np.maximum(np.einsum("...i,...i->...", u, qa), 1e-300))
        hb = np.sqrt(np.maximum(np.einsum("...i,...i->...", u, qb), 1e-300))
        val = np.einsum("...i,...i->...", u, d) - ha - hb
        grad = d - qa / ha[..., None] - qb / hb[..., None]
        return val, grad

    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    starts = [np.where(norm > 1e-12, d / np.maximum(norm, 1e-300), np.array([1.0, 0, 0]))]
    starts += [
        np.broadcast_to(np.eye(3)[k], d.shape)
        * np.where(np.einsum("...i,i->...", d, np.eye(3)[k])[..., None] >= 0, 1.0, -1.0)
        for k in range(3)
    ]
    best = None
    for u in starts:
        u = np.array(u, dtype=float)
        t = np.array(step, dtype=float)
        val, g = value_grad(u)
        earlier = val.copy()
        for k in range(1, iterations + 1):
            if k % STALL_CHECK == 0:  # the ascent is monotone: stop when no problem gains any more
                if np.all(val - earlier <= STALL_GAIN):
                    break
                earlier = val.copy()
            g_t = g - np.einsum("...i,...i->...", g, u)[..., None] * u
            u_new = u + t[..., None] * g_t
            u_new /= np.linalg.norm(u_new, axis=-1, keepdims=True)
            val_new, g_new = value_grad(u_new)
            up = val_new >= val
            u = np.where(up[..., None], u_new, u)
            val = np.where(up, val_new, val)
            g = np.where(up[..., None], g_new, g)
            t = np.where(up, np.minimum(1.5 * t, 1e6 * step), 0.5 * t)
        best = val if best is None else np.maximum(best, val)
    return best
