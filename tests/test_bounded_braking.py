"""The bounded braking law of ``check_stop``: the state rows' rates along the motion, its small
QP, and stops that keep the bounds where the plain law's cross them."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from helpers import case, consistent_state
from scipy.optimize import linprog, minimize

from coopmpc.braking import Brake, RowRates, bounded_acceleration
from coopmpc.constraints import OBSTACLE_ENV, obstacle_env, row_rates
from coopmpc.ocp import rk4_step


@pytest.fixture(scope="module")
def paper1():
    return case("paper-1")


def flow(system, x, u, t, substeps=20):
    """x after t seconds of f with u held (the project's RK4 step, fine substeps; t < 0 runs
    backwards)."""
    return np.array(rk4_step(system.f, t, substeps)(x, u)[0]).ravel()


@pytest.mark.parametrize("name", ["paper-1", "paper-2"])
def test_row_rates_are_the_rows_derivatives_along_the_motion(name):
    """g' = dg + Dg a for every row and g'' = ddg + Ddg a for every row but the joint speeds,
    with a the object's acceleration under a random input, against central differences of
    the rows along the flow of f, the obstacles moving at a random velocity."""
    c = case(name)
    system, cs = c.system, c.ocp().current_state_set
    rates = row_rates(cs, system)
    rng = np.random.default_rng(4)
    m = system.m
    s = c.ocp().situation
    centers, shapes = np.reshape(s.obstacle_center, (-1, 3)), s.obstacle_shape
    velocity = rng.normal(0, 0.5, centers.shape)
    env_rate = np.zeros(OBSTACLE_ENV * len(centers))
    for z, v in enumerate(velocity):
        env_rate[OBSTACLE_ENV * z : OBSTACLE_ENV * z + 3] = v
    second = np.array([k != "velocity" for k in cs.kinds])
    eps = 1e-4
    for _ in range(3):
        x, _ = consistent_state(c, rng, speed=0.4)
        u = np.asarray(c.ocp().u_hold, float) + rng.normal(0, 2.0, system.nu)
        a = np.array(system.f(x, u)).ravel()[m : 2 * m]
        g, dg, Dg, ddg, Ddg = (np.array(o) for o in rates(x, obstacle_env(centers, shapes), env_rate))
        at = [cs(flow(system, x, u, t), obstacle_env(centers + t * velocity, shapes)) for t in (-eps, 0, eps)]
        first = (at[2] - at[0]) / (2 * eps)
        curvature = (at[2] - 2 * at[1] + at[0]) / eps**2
        assert np.allclose(g.ravel(), at[1], rtol=0, atol=1e-12)
        assert np.allclose(dg.ravel() + Dg @ a, first, rtol=1e-5, atol=1e-6)
        assert np.allclose((ddg.ravel() + Ddg @ a)[second], curvature[second], rtol=1e-4, atol=1e-4)
        assert np.allclose(Dg[second], 0.0)  # positions, clearances, determinants: not in v


def test_bounded_acceleration_is_the_nearest_that_keeps_the_rows_and_the_box():
    """On random QPs (an approaching position row that ``a`` does not slow enough, a speed row
    near its bound, a random input box): the box always holds; where rows and box can all be
    kept (found by a linear program), the answer keeps them and no acceleration that does is
    nearer in M's metric (SLSQP); ``a`` itself comes back when it keeps them."""
    rng = np.random.default_rng(7)
    n, rate, feasible = 4, 2.0, 0
    need = 0.5**2 / (0.3 - 0.02)  # room 0.3 closing at 0.5: r'' >= r'^2 / (r - reserve)
    for _ in range(12):
        L = rng.normal(size=(n, n))
        M = L @ L.T + n * np.eye(n)
        a = rng.normal(size=n)
        Ddg, Dg = np.zeros((2, n)), np.zeros((2, n))
        Ddg[0], Dg[1] = rng.normal(size=n), rng.normal(size=n)
        ddg = np.array([need - 1.0 - Ddg[0] @ a, 0.0])  # r'' = need - 1 under a
        dg = np.array([-0.5, 1.0 - Dg[1] @ a])  # the speed (0.9 of 1) grows at 1/s under a
        rows = RowRates(
            np.array([0.3, 0.9]),
            np.array([0.0, -1.0]),
            np.array([np.inf, 1.0]),
            dg,
            Dg,
            ddg,
            Ddg,
            np.array([True, False]),
            np.array([1.0, 1.0]),  # the rows' bound sizes (bound_scale)
        )
        B, b = rng.normal(size=(6, n)), rng.normal(0, 0.1, 6)
        out = bounded_acceleration(a, M, rows, rate, (B, b, np.full(6, -3.0), np.full(6, 3.0)))
        assert np.all(np.abs(B @ out + b) <= 3.0 + 1e-9)
        # the rows as A y <= c: r'' >= need, and r' >= -rate r on the speed's upper side
        A_ub = np.vstack([-Ddg[0], Dg[1], B, -B])
        c_ub = np.r_[ddg[0] - need, rate * 0.1 - dg[1], 3.0 - b, 3.0 + b]
        if linprog(np.zeros(n), A_ub=A_ub, b_ub=c_ub, bounds=[(None, None)] * n).status != 0:
            continue
        feasible += 1
        assert np.all(A_ub @ out <= c_ub + 1e-7)
        cons = [{"type": "ineq", "fun": lambda y, A_ub=A_ub, c_ub=c_ub: c_ub - A_ub @ y}]
        ref = minimize(
            lambda y, M=M, a=a: (y - a) @ M @ (y - a), out, constraints=cons, method="SLSQP", tol=1e-12
        )
        assert (out - a) @ M @ (out - a) <= ref.fun * (1 + 1e-6) + 1e-9
        kept = dataclasses.replace(rows, dg=dg - [0, 1.0], ddg=ddg + [2.0, 0])
        free = (B, b, np.full(6, -np.inf), np.full(6, np.inf))
        assert np.array_equal(bounded_acceleration(a, M, kept, rate, free), a)
    assert feasible >= 6


def test_bounded_stops_keep_the_bounds_where_the_plain_law_crosses_them(paper1):
    """From 60 seeded draws (paper-1's start, the object moving at 0.3-0.9 m/s in a random
    direction and turning), inside every bound: the bounded law has a stop that comes to rest
    inside every bound from each of them; the plain law (deceleration along the current
    motion, clipped to U) has none from some (its stops cross a joint speed bound or two
    agents' clearance)."""
    ocp = paper1.ocp()
    m, cs = ocp.system.m, ocp.current_state_set
    plain, bounded = Brake(ocp), Brake(ocp, bounded=True)

    def has_stop(brake, x):
        stops = [brake.predict(x, rate) for rate in brake.rates]
        return any(s.worst >= 0 and brake._at_rest(s.states[-1]) for s in stops)

    rng = np.random.default_rng(1)
    tried = plain_kept = 0
    for _ in range(60):
        x = paper1.x0.copy()
        v = rng.normal(0, 1, m)
        v[2] = 0.0
        v *= rng.uniform(0.3, 0.9) / np.linalg.norm(v[:2])
        x[m : 2 * m] = v
        if cs.margins(cs(x, None)).min() < 0:
            continue
        tried += 1
        assert has_stop(bounded, x), v
        plain_kept += has_stop(plain, x)
    assert tried >= 20 and plain_kept < tried


def test_compiled_stops_are_the_virtual_machines(paper1):
    """``check_stop`` compiles the brake's functions (its stop interval, the coupled terms and
    the rows' rates) when the back-end compiles: the same stops as in CasADi's VM."""
    ocp = paper1.ocp()
    m = ocp.system.m
    compiled = Brake(ocp, bounded=True, compile=True, wait_for_compiler=True)
    vm = Brake(ocp, bounded=True)
    x = paper1.x0.copy()
    x[m : 2 * m] = [0.3, -0.25, 0.0, 0.25]
    for rate in (1.0, 4.0):
        a, b = compiled.predict(x, rate), vm.predict(x, rate)
        np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-12)
        assert a.worst == pytest.approx(b.worst, abs=1e-12) and a.row == b.row


@pytest.mark.parametrize("bounded", [False, True])
def test_a_stop_that_overflows_ends_inadmissible_without_warnings(paper1, bounded):
    """A state so fast that the braking law's products overflow (what a state next to a
    singularity gives): the stop ends at the first state that is not finite, its margin
    counts as crossed, and NumPy does not warn about what the stop already reports."""
    ocp = paper1.ocp()
    m = ocp.system.m
    brake = Brake(ocp, bounded=bounded)
    x = paper1.x0.copy()
    x[m : 2 * m] = [1e200, -1e200, 0.0, 1e200]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stop = brake.predict(x, 1.0)
    assert not stop.worst >= 0
    assert not np.all(np.isfinite(stop.states[-1]))
    assert len(stop.states) < brake._steps() + 1
