"""Every back-end solves a small problem to the same solution as ipopt; compiled code and its fallback."""

from __future__ import annotations

import re
import warnings
from dataclasses import replace

import numpy as np
import pytest
from helpers import calls_of, case

from coopmpc import codegen
from coopmpc.ocp import OptimalControlProblem
from coopmpc.simulation import Plant
from coopmpc.solvers import BACKENDS, make_backend


def near_goal(scenario):
    """A consistent state 0.3 m and 0.05 rad from the goal, at rest: a small problem."""
    s = scenario.system
    x_O = np.array(scenario.object_pose_des) + np.array([-0.3, 0.2, 0.02, 0.05])
    q, residual = s.inverse_kinematics(x_O, scenario.x_des[2 * s.m :])
    assert residual < 1e-10
    return s.state(x_O, np.zeros(s.m), q)


@pytest.fixture(scope="module", params=["paper-1", "paper-2"])
def problem(request):
    sc = case(request.param)
    ocp = sc.ocp()
    x0 = near_goal(sc)
    reference = make_backend("ipopt", ocp).solve(x0, ocp.initial_guess(x0), None)
    assert reference.success
    return sc, ocp, x0, reference


def test_all_back_ends_are_registered():
    assert {"ipopt", "fatrop", "sqp", "rti"} <= set(BACKENDS)


@pytest.mark.parametrize(
    "name, options",
    [
        ("fatrop", {}),
        ("sqp", {"qp": "daqp"}),
        ("sqp", {"qp": "hpipm"}),
        ("rti", {"qp": "daqp"}),
        ("rti", {"qp": "hpipm"}),
        ("rti", {"sensitivities": "frozen"}),  # its first call converges on the exact linearisation
    ],
)
def test_back_end_reaches_the_ipopt_solution(problem, name, options):
    sc, ocp, x0, reference = problem
    sol = make_backend(name, ocp, options).solve(x0, ocp.initial_guess(x0), None)  # rti: first call converges
    assert sol.success, sol.status
    assert abs(sol.objective - reference.objective) <= 1e-6 * abs(reference.objective)
    np.testing.assert_allclose(sol.w, reference.w, atol=1e-4)


def test_rti_reports_the_constraint_violation_of_its_iterate(problem):
    sc, ocp, x0, reference = problem
    rti = make_backend("rti", ocp)
    rti.solve(x0, ocp.initial_guess(x0), None)
    x1 = x0.copy()
    x1[sc.system.m : 2 * sc.system.m] += 0.05  # a disturbance: the shifted plan is no longer optimal
    sol = rti.solve(x1, ocp.shifted_guess(reference.w, x1), None)
    assert sol.iterations == 1 and sol.success
    assert "violation" in sol.status
    assert rti.last_feedback_time > 0 and rti.last_preparation_time > 0
    # the input it returns is admissible over the first interval on the nonlinear model
    c = ocp.interval_constraints()
    lower, upper = ocp.interval_bounds(0.5 * sc.controller.backoff)
    values = np.array(c(x1, ocp.layout.unpack(sol.w)[1][0], ocp.parameters(x1))).ravel()
    assert np.all((values >= lower) & (values <= upper))


def test_rti_corrects_or_rejects_an_inadmissible_first_interval(problem):
    """With a margin no input can keep (bounds tightened past each other), rti takes its
    corrections and then reports the step as failed rather than apply the input (the hard QPs
    were feasible: the plan is not softened, its first interval is wrong on the model)."""
    sc, ocp, x0, reference = problem
    rti = make_backend("rti", ocp, {"first_interval_margin": 1e4, "max_corrections": 2})
    rti.solve(x0, ocp.initial_guess(x0), None)
    sol = rti.solve(x0, ocp.shifted_guess(reference.w, x0), None)
    assert not sol.success and not sol.softened and "first interval" in sol.status
    assert sol.iterations == 3


@pytest.mark.parametrize("rescue, done", [("ipopt", "Solve_Succeeded"), ("sqp", "converged")])
def test_rti_never_applies_an_iterate_far_from_feasible(problem, rescue, done):
    """An rti step whose iterate violates the model's constraints beyond violation_tol is not
    applied: the sample is solved to convergence instead by the rescue back-end (on the
    softened OCP, here feasible: a success, the plan ipopt finds), or, with hard constraints
    only, reported as failed."""
    sc, ocp, x0, reference = problem
    x1 = x0.copy()
    x1[sc.system.m : 2 * sc.system.m] += 0.05
    rti = make_backend("rti", ocp, {"violation_tol": 1e-12, "rescue": rescue})
    rti.solve(x0, ocp.initial_guess(x0), None)
    sol = rti.solve(x1, ocp.shifted_guess(reference.w, x1), None)
    assert sol.success and sol.status == f"rti step inadmissible, OCP solved by {rescue}: {done}"
    assert sol.iterations > 1
    if rescue == "ipopt":  # the plan is the one ipopt alone finds from that warm start
        solo = make_backend("ipopt", ocp, {}).solve(x1, ocp.shifted_guess(reference.w, x1), None)
        assert np.allclose(sol.w, solo.w, atol=1e-8)
    p = sc.problem
    hard = OptimalControlProblem(p.system, replace(p.config, soft=False), p.situation, p.obstacle_names)
    rti = make_backend("rti", hard, {"violation_tol": 1e-12})
    rti.solve(x0, hard.initial_guess(x0), None)
    sol = rti.solve(x1, hard.shifted_guess(reference.w, x1), None)
    assert not sol.success and "violates" in sol.status


def test_compiled_back_end_matches_the_virtual_machine(tmp_path, monkeypatch):
    """ipopt with its oracles compiled to C (cached in tmp_path) gives the same solution. From an
    empty cache it does not wait for the compiler: it solves in CasADi's virtual machine while
    the oracles compile in the background, then on the compiled oracles."""
    monkeypatch.setenv("COOPMPC_CACHE", str(tmp_path))
    sc = case("paper-2")
    ocp = sc.ocp()
    x0 = near_goal(sc)
    vm = make_backend("ipopt", ocp, {"compile": False}).solve(x0, ocp.initial_guess(x0), None)
    compiled = make_backend("ipopt", ocp, {"compile": True}, None)
    assert compiled.compiling()  # the cache was empty
    early = compiled.solve(x0, ocp.initial_guess(x0), None)
    assert early.objective == vm.objective  # still the virtual machine, whatever the compiler's progress
    compiled.wait_for_compiler()
    assert not compiled.compiling() and any(tmp_path.glob("*.so")), "nothing was compiled"
    sol = compiled.solve(x0, ocp.initial_guess(x0), None)
    assert sol.success and abs(sol.objective - vm.objective) <= 1e-9 * abs(vm.objective)
    waited = make_backend("ipopt", ocp, {"compile": True, "wait_for_compiler": True}, None)
    assert not waited.compiling()  # the cache hit


def test_missing_compiler_warns_and_still_solves(monkeypatch, tmp_path):
    monkeypatch.setenv("COOPMPC_CACHE", str(tmp_path))
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    sc = case("paper-2")
    ocp = sc.ocp()
    x0 = near_goal(sc)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        backend = make_backend("ipopt", ocp, {"compile": True})
    assert any(issubclass(w.category, codegen.CompileWarning) for w in caught)
    assert backend.solve(x0, ocp.initial_guess(x0), None).success


def test_qp_errors_are_reported_not_raised(problem, monkeypatch):
    sc, ocp, x0, reference = problem
    sqp = make_backend("sqp", ocp, {"qp": "hpipm"})

    def broken(**kwargs):
        raise RuntimeError("Error in Function::call for 'ocp_qp' [HpipmInterface]")

    monkeypatch.setattr(sqp.gn, "qp", broken)
    monkeypatch.setattr(sqp.gn, "soft_qp", broken)
    sol = sqp.solve(x0, ocp.initial_guess(x0), None)
    assert not sol.success and "QP error" in sol.status


def test_a_failed_dense_qp_is_reported_with_daqps_status(problem, monkeypatch):
    """DAQP returns its exit flag instead of raising: the step fails with its meaning."""
    sc, ocp, x0, reference = problem
    sqp = make_backend("sqp", ocp, {"qp": "daqp"})
    real_solve = sqp.gn.dense.solve

    def cycling(*args, **kwargs):
        d, lam_g, lam_x, _, _ = real_solve(*args, **kwargs)
        return d, lam_g, lam_x, -2, "cycling"

    monkeypatch.setattr(sqp.gn.dense, "solve", cycling)
    monkeypatch.setattr(ocp, "soft", None)  # no elastic mode to go on with
    sol = sqp.solve(x0, ocp.initial_guess(x0), None)
    assert not sol.success and sol.status == "QP failed: cycling"


def test_sqp_converges_where_the_gauss_newton_steps_alone_stall():
    """paper-1 one sample after the start: the constraints' curvature, weighted by multipliers
    of about 4e3, is left out of the Gauss-Newton Hessian, and full steps were rejected by the
    merit function for 50 iterations. The Levenberg-Marquardt term that grows on each rejected
    step (and shrinks on each full one) lets sqp reach ipopt's solution."""
    sc = case("paper-1")
    ocp = sc.ocp()
    ipopt = make_backend("ipopt", ocp)
    x0 = sc.x0
    first = ipopt.solve(x0, ocp.initial_guess(x0), None)
    _, xs = Plant(sc.system).step(x0, ocp.layout.unpack(first.w)[1][0], 0.0, sc.controller.h)
    x1 = xs[-1]
    guess = ocp.shifted_guess(first.w, x1)
    reference = ipopt.solve(x1, guess, None)
    sqp = make_backend("sqp", ocp)
    sol = sqp.solve(x1, guess, None)
    assert reference.success and sol.success, sol.status
    assert sol.iterations > 1  # not a trivial warm start
    assert abs(sol.objective - reference.objective) <= 1e-6 * abs(reference.objective)
    g, A, grad = sqp.gn.linearise(sol.w, ocp.parameters(x1))
    assert sqp.gn.violation(g) < sqp.options["tol_violation"]


def test_ipopt_retries_on_the_exact_hessian_where_l_bfgs_ends_without_a_solution():
    """paper-2's cold start: L-BFGS needs more than 5 iterations, Newton's steps on the exact
    Hessian fewer. With ``ipopt.max_iter`` 5 the first solve ends at its limit and the retry
    from the same guess reaches the solution of an unlimited solve; without the retry the
    failure is returned; a solve out of its wall time is not retried (no time is left), and
    under a time limit the retry is off unless asked for, then built with the back-end."""
    sc = case("paper-2")
    ocp = sc.ocp()
    x0, guess = sc.x0, ocp.initial_guess(sc.x0)
    reference = make_backend("ipopt", ocp).solve(x0, guess, None)
    assert reference.success and reference.iterations > 5
    limited = make_backend("ipopt", ocp, {"ipopt.max_iter": 5})
    sol = limited.solve(x0, guess, None)
    assert sol.success, sol.status
    assert sol.status.startswith("Maximum_Iterations_Exceeded on L-BFGS, then on the exact Hessian")
    assert limited.exact_hessian().options["ipopt.hessian_approximation"] == "exact"
    assert sol.iterations > 5
    assert abs(sol.objective - reference.objective) <= 1e-6 * abs(reference.objective)
    np.testing.assert_allclose(sol.w, reference.w, atol=1e-4)
    alone = make_backend("ipopt", ocp, {"ipopt.max_iter": 5, "exact_hessian_retry": False})
    failed = alone.solve(x0, guess, None)
    assert not failed.success and failed.status == "Maximum_Iterations_Exceeded"
    out_of_time = make_backend("ipopt", ocp, {"exact_hessian_retry": True}, time_limit=1e-6)
    assert out_of_time._exact is not None  # built with the back-end: no sample waits for it
    late = out_of_time.solve(x0, guess, None)
    assert late.status == "Maximum_WallTime_Exceeded"  # not retried
    assert not make_backend("ipopt", ocp, {}, time_limit=1.0).retry  # default: off under a time limit


def test_a_solve_cut_by_a_signal_is_not_retried_on_the_exact_hessian(monkeypatch):
    """IPOPT returns from a Ctrl-C as from a failure; with the run stopping, the retry is not
    built (nor its Hessian compiled): the failed solve is returned as it is."""
    from coopmpc import interrupts

    sc = case("paper-2")
    ocp = sc.ocp()
    limited = make_backend("ipopt", ocp, {"ipopt.max_iter": 5})
    monkeypatch.setattr(interrupts, "received", lambda: 2)  # SIGINT arrived
    sol = limited.solve(sc.x0, ocp.initial_guess(sc.x0), None)
    assert not sol.success and sol.status == "Maximum_Iterations_Exceeded"
    assert limited._exact is None


@pytest.mark.parametrize("compiled", [True, False], ids=["compile", "vm"])
def test_the_exact_hessian_retry_is_compiled_as_its_back_end(monkeypatch, compiled):
    """The retry's back-end compiles as the L-BFGS one does (the same oracles, so cache hits,
    and the Hessian of the Lagrangian), in the background unless told to wait; without
    ``compile`` nothing is compiled. The compiler is replaced by a record of what it is given."""
    from coopmpc.solvers import nlp

    asked: list[tuple[list[str], bool]] = []

    def record(functions, wait):
        asked.append(([f.name() for f in functions], wait))
        return list(functions)

    monkeypatch.setattr(nlp, "compile_functions", record)
    backend = make_backend("ipopt", case("paper-1").ocp(), {"compile": compiled})
    backend.exact_hessian()
    if not compiled:
        assert asked == []
        return
    oracles = ["nlp_f", "nlp_g", "nlp_jac_g", "nlp_grad_f"]
    assert asked == [(oracles, False), ([*oracles, "nlp_hess_l"], False)]
    assert backend.exact_hessian().options["compile"] is True


def test_rti_cold_start_cut_by_its_time_limit_goes_on_at_the_next_sample(monkeypatch):
    """paper-1's cold start (19 SQP iterations), on a clock that advances one unit per reading
    and a time limit of 5 units (5 SQP iterations): each call ends at the limit, and the next
    goes on from the iterate it left (not from the guess it is given) until an iterate meets
    every constraint. The calls' iterations add up to fewer than two uncut cold starts', and
    that plan is a success (suboptimal MPC: feasible, improved by the samples after)."""
    from types import SimpleNamespace

    from coopmpc.solvers import sqp

    sc = case("paper-1")
    ocp = sc.ocp()
    x0, guess = sc.x0, ocp.initial_guess(sc.x0)
    uncut = make_backend("rti", ocp).solve(x0, guess, None)
    assert uncut.success and uncut.status == "converged"
    clock = iter(range(10**9))
    monkeypatch.setattr(sqp, "time", SimpleNamespace(perf_counter=lambda: float(next(clock))))
    rti = make_backend("rti", ocp, {}, time_limit=5.0)
    starts, converge = [], rti.converge
    monkeypatch.setattr(
        rti, "converge", lambda x, w, start, *a: starts.append(w.copy()) or converge(x, w, start, *a)
    )
    sols = []
    for _ in range(50):
        sols.append(rti.solve(x0, guess, None))
        if sols[-1].success:
            break
    cut, last = sols[:-1], sols[-1]
    assert len(cut) >= 2 and all(s.status == "time limit" and not s.success for s in cut)
    for before, start in zip(cut, starts[1:], strict=True):  # each call began where the last ended
        np.testing.assert_array_equal(start, before.w)
    assert last.success and last.status.startswith(("converged", "time limit: feasible iterate"))
    assert sum(s.iterations for s in sols) <= 2 * uncut.iterations
    assert rti.initialised


def test_rti_with_frozen_sensitivities_steps_on_them_and_keeps_the_constraints():
    """The step per sample is linearised with the frozen sensitivities (its Jacobian differs
    from the exact one once the team moves); a closed loop of 3 s from paper-1's start takes
    one step per sample, with no fallback and no violation on the plant."""
    from coopmpc import simulate
    from coopmpc.analysis import compute_metrics

    sc = case("paper-1")
    rti = make_backend("rti", sc.ocp(), {"sensitivities": "frozen"})
    assert rti.gn.step_lin is not rti.gn.lin
    ocp = rti.ocp
    w = ocp.initial_guess(sc.x0)
    w[ocp.layout.x_index(1)][4:8] += 0.3  # a moving state
    p = ocp.parameters(sc.x0)
    exact, frozen = rti.gn.linearise(w, p), rti.gn.linearise_step(w, p)
    np.testing.assert_array_equal(frozen[0], exact[0])  # the same residuals
    assert 0 < np.abs(frozen[1] - exact[1]).max() < 0.1 * np.abs(exact[1]).max()
    result = simulate(sc.problem, solver="rti", duration=3.0, solver_options={"sensitivities": "frozen"})
    m = compute_metrics(result)
    assert m.fallbacks == 0 and m.violation_points == 0 and m.u_bound_violations == 0
    assert np.all(result.iterations[1:] >= 1) and np.median(result.iterations[1:]) == 1


def test_the_constraint_jacobian_evaluates_each_calls_derivative_once(rng):
    """ground-4-3d's transcription needs more than CasADi's 64 directions per sweep: each
    RK4 step's Jacobian and each check point's state-constraint Jacobian is evaluated once,
    in rti's linearisations (exact and frozen) and in IPOPT's constraint Jacobian alike, and
    the Jacobian is the one CasADi forms in several sweeps."""
    import casadi as ca

    sc = case("ground-4-3d")
    ocp = sc.ocp()
    gn = make_backend("rti", ocp, {"compile": False, "sensitivities": "frozen"}).gn
    ipopt = make_backend("ipopt", ocp, {"compile": False})
    for fn in (gn.lin, gn.step_lin, ipopt.solver.get_function("nlp_jac_g")):
        counts = calls_of(fn)
        # the step's derivative: its custom Jacobian (frozen), or a forward derivative (exact)
        step_derivatives = sum(n for name, n in counts.items() if re.fullmatch(r"jac_F|fwd\d+_F", name))
        assert step_derivatives == counts["F"] == ocp.N
        assert counts["jac_state_constraints"] == counts["state_constraints"]
        for rows in ("midpoint", "barrier"):
            assert counts[f"jac_state_constraints_{rows}"] == counts[f"state_constraints_{rows}"] > 0
    nlp = ocp.transcribe(ca.MX)[0]
    w, p = nlp["x"], nlp["p"]
    swept = ca.Function("swept", [w, p], [ca.jacobian(nlp["g"], w)])
    assert calls_of(swept)["jac_state_constraints"] > calls_of(swept)["state_constraints"]  # several sweeps
    w0 = ocp.initial_guess(sc.x0) + 0.01 * rng.standard_normal(ocp.layout.nw)
    p0 = ocp.parameters(sc.x0)
    _, A, _ = gn.lin(w0, p0)
    np.testing.assert_allclose(np.array(A), np.array(swept(w0, p0)), rtol=1e-12, atol=1e-12)
