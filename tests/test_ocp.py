"""The optimal control problem: integrator order, Riccati terminal weight, solution properties."""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from helpers import Case, calls_of, case

from coopmpc.constraints import COLLISION_KINDS
from coopmpc.ocp import linearisation, minimal_coordinates, one_sweep, rk4_step
from coopmpc.simulation import Plant
from coopmpc.solvers import make_backend


@pytest.fixture(scope="module")
def scenario():
    return case("paper-1")


@pytest.fixture(scope="module")
def ocp(scenario):
    return scenario.ocp()


@pytest.fixture(scope="module")
def backend(ocp):
    return make_backend("ipopt", ocp)


def moving_state(scenario):
    x = scenario.x0.copy()
    x[4:8] = [0.4, 0.3, 0.05, 0.1]
    return x


def test_rk4_is_fourth_order_against_the_plant(scenario):
    """Halving the substep divides the one-interval error by about 2^4."""
    system = scenario.system
    x = moving_state(scenario)
    u = system.holding_wrench(x) + np.array([3, 2, 1, 0.3, 3, 2, -1, 0.2])
    _, xs = Plant(system, rtol=1e-12, atol=1e-12).step(x, u, 0.0, 0.1)
    errors = [np.abs(np.array(rk4_step(system.f, 0.1, n)(x, u)[0]).ravel() - xs[-1]).max() for n in (2, 4, 8)]
    assert errors[0] / errors[1] > 10 and errors[1] / errors[2] > 10, errors


def test_interior_substep_states_lie_on_the_trajectory(scenario):
    system = scenario.system
    x = moving_state(scenario)
    u = system.holding_wrench(x)
    F = rk4_step(system.f, 0.1, 4)
    x_next, x_sub = (np.array(v) for v in F(x, u))
    first = np.array(rk4_step(system.f, 0.025, 1)(x, u)[0]).ravel()
    assert x_sub.shape == (system.nx, 3)
    np.testing.assert_allclose(x_sub[:, 0], first, atol=1e-12)


def test_substep_midpoints_lie_on_the_trajectory(scenario):
    """With midpoints the check points are, in time order, every substep's middle (its cubic
    Hermite interpolant) and the interior ends; the ends and the next state are unchanged, and
    the middles are fourth-order accurate: halving the substep divides their largest error
    against the plant by about 2^4."""
    system = scenario.system
    x = moving_state(scenario)
    u = system.holding_wrench(x) + np.array([3, 2, 1, 0.3, 3, 2, -1, 0.2])
    x_next, x_sub = (np.array(v) for v in rk4_step(system.f, 0.1, 2, midpoints=True)(x, u))
    plain_next, plain_sub = (np.array(v) for v in rk4_step(system.f, 0.1, 2)(x, u))
    assert x_sub.shape == (system.nx, 3)
    np.testing.assert_array_equal(x_next, plain_next)
    np.testing.assert_array_equal(x_sub[:, 1], plain_sub[:, 0])
    errors = []
    for n in (2, 4, 8):
        x_sub = np.array(rk4_step(system.f, 0.1, n, midpoints=True)(x, u)[1])
        _, xs = Plant(system, rtol=1e-13, atol=1e-13, record=2 * n).step(x, u, 0.0, 0.1)
        errors.append(max(np.abs(x_sub[:, j] - xs[j]).max() for j in range(0, 2 * n - 1, 2)))
    assert errors[0] / errors[1] > 10 and errors[1] / errors[2] > 10, errors


def step_jacobian(F: ca.Function) -> ca.Function:
    """(x, u, theta) -> (d[x_next; vec x_sub]/d(x, u, theta), x_next, x_sub), by CasADi's AD of
    F called (MX), as in the transcription."""
    args = [ca.MX.sym(F.name_in(k), F.sparsity_in(k)) for k in range(F.n_in())]
    x_next, x_sub = F(*args)
    out = ca.vertcat(x_next, ca.vec(x_sub))
    return ca.Function("J", args, [ca.jacobian(out, ca.vertcat(*args)), x_next, x_sub])


@pytest.mark.parametrize("midpoints", [False, True])
@pytest.mark.parametrize("substeps", [1, 3])
def test_frozen_sensitivities_are_exact_for_a_linear_model(substeps, midpoints):
    """f(x, u, theta) = A x + B u + T theta: its Jacobian is the same at every stage, so freezing
    it per substep changes nothing."""
    rng = np.random.default_rng(substeps)
    A, B, T = rng.standard_normal((5, 5)), rng.standard_normal((5, 3)), rng.standard_normal((5, 2))
    x, u, th = ca.MX.sym("x", 5), ca.MX.sym("u", 3), ca.MX.sym("theta", 2)
    f = ca.Function("f", [x, u, th], [ca.mtimes(A, x) + ca.mtimes(B, u) + ca.mtimes(T, th)])
    point = [rng.standard_normal(5), rng.standard_normal(3), rng.standard_normal(2)]
    exact, frozen = (
        [np.array(v) for v in step_jacobian(rk4_step(f, 0.3, substeps, ca.MX, midpoints, s))(*point)]
        for s in ("exact", "frozen")
    )
    for a, b in zip(exact, frozen, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("midpoints", [False, True])
def test_frozen_sensitivities_converge_to_the_exact_ones(scenario, midpoints):
    """On the paper's nonlinear model, moving: F's value is untouched, and the frozen Jacobian's
    error (relative to d x_next/dz - I, the part the step adds) falls with the step at least
    as fast as the step (it is O(h) of the change of f's Jacobian over a substep)."""
    system = scenario.system
    x = moving_state(scenario)
    u = system.holding_wrench(x) + np.array([3, 2, 1, 0.3, 3, 2, -1, 0.2])
    point = [x, u, np.array(system.theta_nominal)]
    errors = []
    for h in (0.1, 0.01):
        exact, frozen = (
            [np.array(v) for v in step_jacobian(rk4_step(system.f_param, h, 2, ca.MX, midpoints, s))(*point)]
            for s in ("exact", "frozen")
        )
        np.testing.assert_array_equal(frozen[1], exact[1])
        np.testing.assert_array_equal(frozen[2], exact[2])
        J, Jz = exact[0], frozen[0]
        errors.append(np.abs(Jz - J).max() / np.abs(J - np.eye(*J.shape)).max())
    assert errors[0] > 0 and errors[1] < errors[0] / 10, errors


def test_frozen_sensitivities_keep_the_constraint_jacobians_sparsity(ocp):
    """rti's QP is set up on the exact Jacobian's sparsity, and its frozen steps fill it."""
    exact, frozen = (ocp.transcribe(ca.MX, sensitivities=s)[0] for s in ("exact", "frozen"))
    assert ca.jacobian(frozen["g"], frozen["x"]).sparsity() == ca.jacobian(exact["g"], exact["x"]).sparsity()


def test_frozen_sensitivities_need_mx(scenario):
    with pytest.raises(ValueError, match="sym=ca.MX"):
        rk4_step(scenario.system.f_param, 0.1, 2, ca.SX, sensitivities="frozen")


def test_midpoints_check_the_speed_bounds_in_the_middle_of_every_substep(scenario):
    """``controller.check_midpoints``: the speed rows at every substep's middle join the rows of
    every stage (with their bounds and slacks) and rti's first-interval check; the other rows
    stay at the substep ends."""
    plain = Case(scenario.scenario.with_changes({"controller.check_midpoints": False})).ocp()
    ocp = Case(scenario.scenario.with_changes({"controller.check_midpoints": True})).ocp()
    speed = [i for i, kind in enumerate(ocp.state_set.kinds) if kind == "velocity"]
    substeps = scenario.controller.rk_substeps
    _, lbg, ubg, _, ng_stage = ocp.transcribe()
    _, plain_lbg, _, _, plain_ng = plain.transcribe()
    assert len(speed) > 0 and ng_stage[0] - plain_ng[0] == substeps * len(speed)
    assert len(lbg) - len(plain_lbg) == ocp.N * substeps * len(speed)
    assert ocp.soft.n - plain.soft.n == 2 * ocp.N * substeps * len(speed)  # two-sided rows
    middle = [b for b in ocp._stage_blocks(1) if b.tag == "midpoint"]
    assert [b.j for b in middle] == list(range(1, 2 * substeps, 2))
    assert all(list(b.state_rows) == speed for b in middle)
    assert middle[0].names[0].endswith(f"at t+{1.25 * ocp.h:.3g} s")
    x = moving_state(scenario)
    u = scenario.system.holding_wrench(x) + np.array([3, 2, 1, 0.3, 3, 2, -1, 0.2])
    values = np.array(ocp.interval_constraints()(x, u, ocp.parameters(x))).ravel()
    lower, upper = ocp.interval_bounds(0.01)
    n = len(ocp.state_set.names)
    assert len(values) == len(lower) == substeps * (n + len(speed))
    _, x_sub = (np.array(v) for v in ocp.F(x, u, ocp.situation.theta))
    np.testing.assert_allclose(values[: len(speed)], ocp.state_set(x_sub[:, 0])[speed], rtol=1e-12)
    lo, hi = ocp.state_set.tightened(0.01)
    np.testing.assert_array_equal(lower[: len(speed)], lo[speed])
    np.testing.assert_array_equal(upper[len(speed) : len(speed) + n], hi)


def test_the_midpoint_rows_are_differentiated_through_their_rows_of_the_jacobian(scenario):
    """The speed rows checked at the midpoints (``ConstraintSet.rows_function``) have those rows
    of g's Jacobian as their own, equal to CasADi's AD of the rows; a linearisation with
    midpoints calls them as it calls g, generating no forward derivatives of them (which
    made tiago-3-table's linearisation 50 MB of C instead of 14)."""
    ocp = Case(scenario.scenario.with_changes({"controller.check_midpoints": True})).ocp()
    rows_fn = ocp.midpoint_constraints
    rows = list(ocp._midpoint_rows)
    x = moving_state(scenario)
    env = ocp.state_set.env0
    g = np.array(rows_fn(x, env)).ravel()
    np.testing.assert_array_equal(g, ocp.state_set(x, env)[rows])
    jac_x, _ = (np.array(ca.densify(v)) for v in rows_fn.jacobian()(x, env, g))
    X = ca.SX.sym("x", len(x))
    ad = ca.Function("ad", [X], [ca.jacobian(ocp.state_set.function(X, env)[rows], X)])
    np.testing.assert_allclose(jac_x, np.array(ca.densify(ad(x))), rtol=1e-12, atol=1e-12)
    nlp = ocp.transcribe(ca.MX)[0]
    lin = ca.Function("lin", [nlp["x"], nlp["p"]], [ca.jacobian(nlp["g"], nlp["x"])])
    source = ca.CodeGenerator("lin_midpoints")
    source.add(lin)
    code = source.dump()
    assert f"jac_{rows_fn.name()}" in code and not re.search(rf"fwd\d+_{rows_fn.name()}", code)


def test_midpoints_keep_a_speed_that_peaks_between_substep_ends_inside_its_bound():
    """A random paper-2 scene (no obstacle, the goal 10.5 m away): at t = 0.5 s an arm's joint
    speed, sped up to 0.988 of its bound, turns 20 ms after the new input, between two substep
    ends, and its peak crosses the bound by 0.045 % (audited at 10 points per sample). Checked
    in the substeps' middles as well, it stays inside."""
    import coopmpc
    from coopmpc.analysis import compute_metrics

    base = coopmpc.load_scenario("paper-2")
    scene = base.with_changes(
        {
            "object_pose_des": [-4.744424014458673, -11.56850887075582, 0.907106781187, 1.570796326795],
            **{f"agents.{i}.q_des": "auto" for i in range(len(base.agents))},
        }
    )
    speeds = {}
    for midpoints in (False, True):
        problem = coopmpc.build(scene.with_changes({"controller.check_midpoints": midpoints}))
        metrics = compute_metrics(coopmpc.simulate(problem, solver="rti", duration=0.8))
        speeds[midpoints] = max(metrics.max_abs_qdot.values())
        assert bool(metrics.violations) == (not midpoints), metrics.violations
    assert speeds[False] > 1.0 > speeds[True]


def test_interval_constraints_are_the_path_constraints_where_the_plant_goes(scenario):
    """The rows rti checks its first input with: the state constraints at the plant's own
    states at the substep times and at the end of the interval, and the backoff margin (the
    substep ends only: the midpoints' rows are the test above's)."""
    ocp = Case(scenario.scenario.with_changes({"controller.check_midpoints": False})).ocp()
    system = scenario.system
    x = moving_state(scenario)
    u = system.holding_wrench(x) + np.array([3, 2, 1, 0.3, 3, 2, -1, 0.2])
    c = ocp.interval_constraints()
    lower, upper = ocp.interval_bounds(0.01)
    values = np.array(c(x, u, ocp.parameters(x))).ravel()
    n, substeps = len(ocp.state_set.names), scenario.controller.rk_substeps
    assert len(values) == n * substeps and ocp.torque_set is None  # paper-1: box inputs
    plant = Plant(system, rtol=1e-12, atol=1e-12, record=substeps)
    _, xs = plant.step(x, u, 0.0, scenario.controller.h)
    for j in range(substeps):
        expected = ocp.state_set(xs[j])
        np.testing.assert_allclose(values[j * n : (j + 1) * n], expected, atol=1e-4)  # RK4, 2 x 50 ms
    lo, hi = ocp.state_set.tightened(0.01)
    np.testing.assert_array_equal(lower, np.tile(lo, substeps))
    np.testing.assert_array_equal(upper, np.tile(hi, substeps))
    assert np.all(upper[np.isfinite(upper)] < np.tile(ocp.state_set.upper, substeps)[np.isfinite(upper)])


@pytest.mark.parametrize(
    "changes",
    [
        {"controller.check_midpoints": False},
        {"controller.check_midpoints": True},
        {"controller.input_set": "torque"},
    ],
)
def test_the_transcriptions_first_interval_is_the_interval_check(scenario, changes):
    """rti checks its first input with the transcription's own evaluations of stage 0: they are
    interval_constraints' rows from (x_0, u_0), with the midpoints' and the torques' rows."""
    ocp = Case(scenario.scenario.with_changes(changes)).ocp() if changes else scenario.ocp()
    nlp = ocp.transcribe(ca.MX, first=True)[0]
    first = ca.Function("first", [nlp["x"], nlp["p"]], [nlp.pop("first")])
    reference = ocp.interval_constraints()
    rng = np.random.default_rng(3)
    x = moving_state(scenario)
    for _ in range(3):
        w = ocp.initial_guess(x) + 0.05 * rng.standard_normal(ocp.layout.nw)
        x0, u0 = w[ocp.layout.x_index(0)], w[ocp.layout.u_index(0)]
        p = ocp.parameters(x + 0.05 * rng.standard_normal(len(x)))  # not x_0: the rows are of w
        expected = np.array(reference(x0, u0, p)).ravel()
        np.testing.assert_allclose(np.array(first(w, p)).ravel(), expected, rtol=1e-12, atol=1e-12)
    assert len(expected) == len(ocp.interval_bounds(0.0)[0])
    assert set(nlp) == {"x", "p", "f", "g"}


def test_minimal_coordinates_are_tangent_to_the_grasp_constraint(scenario):
    system = scenario.system
    x_des = scenario.x_des
    T = minimal_coordinates(system, x_des)
    R = ca.Function("dr", [system.x_sym], [ca.jacobian(system.grasp_residual(system.x_sym), system.x_sym)])
    np.testing.assert_allclose(np.array(R(x_des)) @ T, 0, atol=1e-9)


def test_riccati_weight_solves_the_riccati_equation_and_stabilises(scenario, ocp):
    """P_z solves the DARE of the minimal linearisation; the LQR closed loop is stable."""
    system = scenario.system
    m, h = system.m, ocp.h
    P = ocp.P
    np.testing.assert_allclose(P, P.T, atol=1e-9)
    assert np.linalg.eigvalsh(P)[0] > -1e-9
    Pz = P[: 2 * m, : 2 * m]
    assert np.linalg.eigvalsh(Pz)[0] > 0
    A, B = linearisation(system, ocp.x_des, ocp.u_hold)
    T = minimal_coordinates(system, ocp.x_des)
    Az, Bz = (A @ T)[: 2 * m], B[: 2 * m]
    n = 2 * m
    big = np.zeros((n + system.nu, n + system.nu))
    big[:n, :n], big[:n, n:] = Az, Bz
    E = scipy.linalg.expm(big * h)
    Ad, Bd = E[:n, :n], E[:n, n:]
    Qz, R = h * T.T @ ocp.Q @ T, h * ocp.R
    K = np.linalg.solve(R + Bd.T @ Pz @ Bd, Bd.T @ Pz @ Ad)
    np.testing.assert_allclose(ocp.K[:, : 2 * m], K, atol=1e-9 * np.abs(K).max())
    residual = Ad.T @ Pz @ Ad - Pz - Ad.T @ Pz @ Bd @ K + Qz
    assert np.abs(residual).max() < 1e-8 * np.abs(Pz).max()
    assert np.abs(np.linalg.eigvals(Ad - Bd @ K)).max() < 1


def test_holding_wrench_balances_gravity(scenario):
    system = scenario.system
    x = scenario.x_des
    u = system.holding_wrench(x)
    np.testing.assert_allclose(np.array(system.f(x, u)).ravel(), 0, atol=1e-10)


def test_at_the_goal_the_optimum_is_to_hold_still(ocp, backend):
    sol = backend.solve(ocp.x_des, ocp.initial_guess(ocp.x_des), None)
    assert sol.success, sol.status
    X, U = ocp.layout.unpack(sol.w)
    np.testing.assert_allclose(U, np.tile(ocp.u_hold, (ocp.N, 1)), atol=1e-5)
    assert sol.objective < 1e-8


def test_the_paper_cost_is_not_zero_at_the_goal():
    """With u^T R u (paper-1-as-printed) holding still at the goal is not optimal: it trades sag for input."""
    ocp = case("paper-1-as-printed").ocp()
    sol = make_backend("ipopt", ocp).solve(ocp.x_des, ocp.initial_guess(ocp.x_des), None)
    assert sol.success
    assert sol.objective > 1e-2
    U = ocp.layout.unpack(sol.w)[1]
    assert U[0][2] < ocp.u_hold[2] - 1e-2 and U[0][6] < ocp.u_hold[6] - 1e-2  # it lets the object sag


def test_solution_satisfies_every_constraint_and_the_barrier(scenario, ocp, backend):
    x0 = moving_state(scenario)
    sol = backend.solve(x0, ocp.initial_guess(x0), None)
    assert sol.success, sol.status
    g = np.array(
        ca.Function("g", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["g"]])(sol.w, ocp.parameters(x0))
    ).ravel()
    assert np.all(g >= ocp.lbg - 1e-6) and np.all(g <= ocp.ubg + 1e-6)
    assert np.all(sol.w >= ocp.lbw) and np.all(sol.w <= ocp.ubw)
    X, _ = ocp.layout.unpack(sol.w)
    cs = ocp.state_set
    rows = np.array([k in COLLISION_KINDS for k in cs.kinds])
    gamma = scenario.controller.collision_decay
    h = np.array([cs(x)[rows] for x in X])
    assert np.all(h[1:] >= (1 - gamma) * h[:-1] - 1e-7)


def test_shifted_guess_keeps_the_tail_of_the_plan(ocp, scenario):
    x0 = moving_state(scenario)
    w = ocp.initial_guess(x0)
    X, U = ocp.layout.unpack(w)
    U = U + np.arange(ocp.N)[:, None]
    w = ocp.layout.pack(X, U)
    X2, U2 = ocp.layout.unpack(ocp.shifted_guess(w, x0))
    np.testing.assert_allclose(U2[:-1], U[1:])
    np.testing.assert_allclose(X2[0], x0)


def test_mx_transcription_matches_the_sx_one(ocp, scenario):
    """The MX transcription (function calls, for structure-exploiting back-ends) is the same NLP."""
    nlp, lbg, ubg, eq, ng_stage = ocp.transcribe(ca.MX)
    x0 = moving_state(scenario)
    w = ocp.initial_guess(x0) + 0.01
    p = ocp.parameters(x0)
    sx = ca.Function("sx", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["g"], ocp.nlp["f"]])
    mx = ca.Function("mx", [nlp["x"], nlp["p"]], [nlp["g"], nlp["f"]])
    for a, b in zip(sx(w, p), mx(w, p), strict=True):
        np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(lbg, ocp.lbg)
    np.testing.assert_array_equal(ubg, ocp.ubg)
    assert eq == ocp.equality and ng_stage == ocp.ng_stage
    nx = scenario.system.nx
    assert len(ocp.lbg) == ocp.N * nx + sum(ng_stage)  # stage-wise: gaps plus per-stage constraints


def test_the_rk4_steps_derivative_evaluates_fs_jacobian_once_per_stage():
    """An RK4 step of more than CasADi's 64 directions per sweep (here 80 inputs, as the
    8-agent team's 69): its Jacobian, formed by forward derivatives of the step, evaluates
    f's Jacobian once per evaluation of f in the step, not once per sweep, and is exact
    against finite differences."""
    from coopmpc.system import CALL_DERIVATIVES

    rng = np.random.default_rng(3)
    x, u = ca.SX.sym("x", 50), ca.SX.sym("u", 30)
    A, B = rng.standard_normal((50, 50)) / 10, rng.standard_normal((50, 30))
    f = ca.Function("f", [x, u], [ca.mtimes(A, ca.sin(x)) + ca.mtimes(B, u) * ca.cos(x[0])], CALL_DERIVATIVES)
    F = rk4_step(f, 0.1, 2, ca.MX, midpoints=True)
    X, U = ca.MX.sym("x", 50), ca.MX.sym("u", 30)
    z = ca.vertcat(X, U)
    J = ca.Function("J", [X, U], [ca.jacobian(F(X, U)[0], z, {"helper_options": one_sweep(80)})])
    assert calls_of(J).get("jac_f") == calls_of(F)["f"] == 9  # 2 substeps x 4 stages, and f at the end
    x0, u0 = rng.standard_normal(50), rng.standard_normal(30)
    jac = np.array(J(x0, u0))
    eps = 1e-6
    for col in rng.choice(80, 6, replace=False):
        dz = np.zeros(80)
        dz[col] = eps
        up = np.array(F(x0 + dz[:50], u0 + dz[50:])[0]).ravel()
        down = np.array(F(x0 - dz[:50], u0 - dz[50:])[0]).ravel()
        np.testing.assert_allclose(jac[:, col], (up - down) / (2 * eps), rtol=1e-6, atol=1e-7)
