"""Collision rows of coopmpc.constraints: the exact (Perram-Wertheim) and the conservative forms.

The exact row ``h = F* - 1`` is tight: with ``t*`` the centre distance at which two
ellipsoids touch along a direction (found by bisection on the independent NumPy
signed distance), ``F* = (t / t*)^2`` for every distance t (F* is the square of the
scale factor at which the ellipsoids touch), so pairs placed just apart are accepted
and pairs just overlapping are rejected, for random shapes and orientations. The
conservative row never accepts an overlap and lies below the exact one.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from coopmpc.constraints import ellipsoid_separation, trace_ratio
from coopmpc.geometry import contact_function, ellipsoid_shape, ellipsoid_signed_distance

d_sym = ca.SX.sym("d", 3)
Qa_sym, Qb_sym = ca.SX.sym("Qa", 3, 3), ca.SX.sym("Qb", 3, 3)


def separation_function(method: str, ratio: float) -> ca.Function:
    h = ellipsoid_separation(d_sym, Qa_sym, ca.DM.zeros(3), Qb_sym, ratio, method)
    return ca.Function("h", [d_sym, Qa_sym, Qb_sym], [h, ca.gradient(h, d_sym)])


def random_shape(rng: np.random.Generator, aspect: float) -> np.ndarray:
    """P of an ellipsoid with semi-axes spread over a factor ``aspect``, randomly rotated."""
    axes = np.exp(rng.uniform(0, np.log(aspect), 3)) * rng.uniform(0.2, 1.0)
    R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    return ellipsoid_shape(axes, R)


def touching_distances(u: np.ndarray, P_a: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """t* per pair (batched): E_a centred at t* u touches E_b centred at the origin.

    Bisection on the sign of the independent NumPy signed distance.
    """
    lo = np.zeros(len(u))
    hi = 10.0 * (np.linalg.eigvalsh(P_a)[:, 0] ** -0.5 + np.linalg.eigvalsh(P_b)[:, 0] ** -0.5)
    origin = np.zeros_like(u)
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        apart = ellipsoid_signed_distance(mid[:, None] * u, P_a, origin, P_b) > 0
        hi, lo = np.where(apart, mid, hi), np.where(apart, lo, mid)
    return 0.5 * (lo + hi)


@pytest.fixture(scope="module")
def pairs() -> list:
    rng = np.random.default_rng(3)
    shapes = [(random_shape(rng, a), random_shape(rng, a)) for a in (1.0, 3.0, 10.0, 30.0) for _ in range(6)]
    P_a, P_b = np.array([s[0] for s in shapes]), np.array([s[1] for s in shapes])
    u = rng.normal(size=(len(shapes), 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t_star = touching_distances(u, P_a, P_b)
    return list(zip(u, P_a, P_b, t_star, strict=True))


def test_exact_row_is_the_square_of_the_scale_factor_to_contact(pairs):
    h = separation_function("exact", 1.0)
    for u, P_a, P_b, t_star in pairs:
        Q_a, Q_b = np.linalg.inv(P_a), np.linalg.inv(P_b)
        for t in (0.3, 0.9, 1.0, 1.1, 2.5):
            value = float(h(t * t_star * u, Q_a, Q_b)[0])
            assert value + 1 == pytest.approx(t**2, rel=1e-7)


@pytest.mark.parametrize("margin", [1e-3, 1e-5])
def test_exact_row_accepts_just_apart_and_rejects_just_overlapping(pairs, margin):
    h = separation_function("exact", 1.0)
    for u, P_a, P_b, t_star in pairs:
        Q_a, Q_b = np.linalg.inv(P_a), np.linalg.inv(P_b)
        apart, overlapping = (t_star * (1 + margin)) * u, (t_star * (1 - margin)) * u
        assert ellipsoid_signed_distance(apart, P_a, np.zeros(3), P_b) > 0
        assert ellipsoid_signed_distance(overlapping, P_a, np.zeros(3), P_b) < 0
        assert float(h(apart, Q_a, Q_b)[0]) > 0
        assert float(h(overlapping, Q_a, Q_b)[0]) < 0


def test_conservative_row_is_a_lower_bound_that_rejects_some_separated_pairs(pairs):
    exact = separation_function("exact", 1.0)
    rejected = 0
    for u, P_a, P_b, t_star in pairs:
        Q_a, Q_b = np.linalg.inv(P_a), np.linalg.inv(P_b)
        conservative = separation_function("conservative", trace_ratio(Q_a, Q_b))
        for t in (0.9, 1.001, 1.2):
            d = t * t_star * u
            h_c, h_e = float(conservative(d, Q_a, Q_b)[0]), float(exact(d, Q_a, Q_b)[0])
            assert h_c <= h_e + 1e-12
            if t < 1:
                assert h_c < 0
        rejected += float(conservative(1.001 * t_star * u, Q_a, Q_b)[0]) < 0
    assert rejected >= len(pairs) // 2  # random non-spherical shapes: most just-apart pairs


def test_spheres_need_no_maximisation():
    """For spheres both rows are |d|^2 / (r_a + r_b)^2 - 1."""
    r_a, r_b, d = 0.7, 1.3, np.array([1.0, 2.0, -0.5])
    Q_a, Q_b = np.eye(3) * r_a**2, np.eye(3) * r_b**2
    for method in ("exact", "conservative"):
        value = float(separation_function(method, trace_ratio(Q_a, Q_b))(d, Q_a, Q_b)[0])
        assert value == pytest.approx(d @ d / (r_a + r_b) ** 2 - 1, rel=1e-12)


def test_exact_row_gradient_against_finite_differences(pairs):
    h = separation_function("exact", 1.0)
    eps = 1e-6
    for u, P_a, P_b, t_star in pairs:
        Q_a, Q_b = np.linalg.inv(P_a), np.linalg.inv(P_b)
        d = 1.2 * t_star * u
        grad = np.array(h(d, Q_a, Q_b)[1]).ravel()
        fd = [
            (float(h(d + eps * e, Q_a, Q_b)[0]) - float(h(d - eps * e, Q_a, Q_b)[0])) / (2 * eps)
            for e in np.eye(3)
        ]
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_contact_function_is_concave_with_the_maximum_inside(pairs, rng):
    for u, P_a, P_b, t_star in pairs[:8]:
        Q_a, Q_b = np.linalg.inv(P_a), np.linalg.inv(P_b)
        lam = np.linspace(0.001, 0.999, 400)
        F = np.array([float(contact_function(ca.DM(t_star * u), ca.DM(Q_a), ca.DM(Q_b), x)) for x in lam])
        assert np.all(np.diff(F, 2) <= 1e-12)
        assert F.max() == pytest.approx(1.0, rel=1e-5)  # touching: F* = 1
