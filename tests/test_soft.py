"""The softened OCP: exact where the hard one is feasible, solvable where it is not, in every back-end;
the braking fallback; the diagnosis of a failed sample."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import case

from coopmpc.braking import Brake
from coopmpc.controller import Controller
from coopmpc.ocp import OptimalControlProblem
from coopmpc.solvers import Solution, make_backend


@pytest.fixture(scope="module")
def paper1():
    return case("paper-1")


def pair(c, **config):
    """The hard and the softened OCP of a case."""
    p = c.problem
    hard = OptimalControlProblem(
        p.system, dataclasses.replace(p.config, soft=False, **config), p.situation, p.obstacle_names
    )
    soft = OptimalControlProblem(
        p.system, dataclasses.replace(p.config, soft=True, **config), p.situation, p.obstacle_names
    )
    return hard, soft


def fast_state(c, speed: float) -> np.ndarray:
    """The start with the object moving at ``speed`` along x: the bases' speed bounds (1 m/s)
    cannot be met within the first 0.05 s when speed is well above them."""
    x = c.x0.copy()
    m = c.system.m
    x[m] = speed
    return x


@pytest.mark.parametrize("name", ["paper-1", "paper-2"])
def test_softened_solution_is_the_hard_one_where_that_is_feasible(name):
    """Exact penalty: from the hard optimum, ipopt on the softened NLP stays there with zero slack,
    and every multiplier of a state row (relative to its scale) is below the penalty weight."""
    c = case(name) if name != "paper-1" else case("paper-1")
    hard, soft = pair(c)
    h = make_backend("ipopt", hard, {"compile": False}).solve(c.x0, hard.initial_guess(c.x0), None)
    assert h.success
    s = make_backend("ipopt", soft, {"compile": False}).solve(c.x0, h.w, h.lam_g)
    assert s.success and not s.softened and s.max_slack < 1e-6
    np.testing.assert_allclose(s.w, h.w, atol=1e-5 * max(1.0, np.abs(h.w).max()))
    assert abs(s.objective - h.objective) <= 1e-6 * abs(h.objective)
    sc = soft.soft
    relative = np.abs(h.lam_g[sc.rows]) * soft.slack_scale
    assert relative.max() < soft.situation.slack_weight


@pytest.mark.parametrize("solver", ["sqp", "rti"])
def test_sqp_back_ends_take_the_hard_qp_where_it_is_feasible(paper1, solver):
    hard, soft = pair(paper1)
    a = make_backend(solver, hard, {"compile": False}).solve(paper1.x0, hard.initial_guess(paper1.x0), None)
    b = make_backend(solver, soft, {"compile": False}).solve(paper1.x0, soft.initial_guess(paper1.x0), None)
    assert a.success and b.success and not b.softened
    np.testing.assert_array_equal(a.w, b.w)


@pytest.mark.parametrize("solver", ["ipopt", "sqp", "rti"])
def test_an_infeasible_state_gets_the_least_violating_plan(paper1, solver):
    """Moving at 2.5 m/s, the speed bounds of 1 m/s cannot hold within the horizon: the hard OCP
    has no solution, the softened one has, reported as softened (not a success), with its slack
    and the speed rows it relaxes named; the plan decelerates as hard as U allows."""
    hard, soft = pair(paper1)
    x = fast_state(paper1, 2.5)
    h = make_backend(solver, hard, {"compile": False}).solve(x, hard.initial_guess(x), None)
    assert not h.success
    backend = make_backend(solver, soft, {"compile": False})
    if solver == "rti":  # initialise at a feasible state, as a running loop is
        backend.solve(paper1.x0, soft.initial_guess(paper1.x0), None)
    s = backend.solve(x, soft.initial_guess(x), None)
    assert s.softened and not s.success and s.max_slack > 0.1
    relaxed = [soft.soft.names[k] for k in np.argsort(s.slack)[::-1][:3]]
    assert all("speed bound" in n for n in relaxed), relaxed
    X, U = soft.layout.unpack(s.w)
    m = paper1.system.m
    assert X[-1, m] < X[0, m]  # slowing down
    assert np.all(U >= soft.lbw[soft.layout.u_index(0)] - 1e-9) and np.all(
        U <= soft.ubw[soft.layout.u_index(0)] + 1e-9
    )


def test_braking_law_decays_the_object_velocity_exponentially(paper1):
    """On the model, G^T u = g + C v - k M v gives v' = -k v: v(h) = v(0) exp(-k h)."""
    ocp = paper1.ocp()
    brake = Brake(ocp)
    x = fast_state(paper1, 0.05)  # slow enough that the braking input stays inside U
    m, h = paper1.system.m, 0.01
    for rate in (1.0, 4.0):
        u = brake.law(x, rate)
        assert np.all(u > ocp.u_lower) and np.all(u < ocp.u_upper)
        x1 = np.array(ocp.F(x, u, ocp.situation.theta)[0]).ravel()
        # u is held over the step (zero-order hold): v' = -k v at the start only, so to first order
        np.testing.assert_allclose(x1[m : 2 * m], x[m : 2 * m] * np.exp(-rate * ocp.h), rtol=0.2, atol=1e-3)
    del h


class FailingBackend:
    """Wraps a back-end; every solve from sample ``first`` on fails, as a solver that gives up."""

    name = "failing"
    options: dict = {}

    def __init__(self, inner, first: int) -> None:
        self.inner, self.first, self.calls = inner, first, 0

    def solve(self, x0, w_guess, lam_guess):
        self.calls += 1
        if self.calls >= self.first:
            return Solution(w_guess, np.zeros(1), False, "forced failure", 0, 0.0, np.nan)
        return self.inner.solve(x0, w_guess, lam_guess)


@pytest.mark.parametrize("rates, by", [(None, {"law"}), ((0.02,), {"ocp"})], ids=["law", "braking-ocp"])
def test_failed_solves_near_the_sphere_brake_without_collision(paper1, rates, by):
    """paper-1's team heads for the gap beside the sphere; from t = 3 s on every solve fails. The
    controller brakes: the team comes to rest holding the object, inputs in U, and no body ever
    touches the sphere or another (audited at 10 points per sample on the plant). With the
    braking rates the law stops inside every bound; with only a rate far too slow to stop
    before the sphere (0.02/s: no rate's stop keeps the bounds), the braking OCP does."""
    from coopmpc.simulation import Plant

    ocp = paper1.ocp()
    ctrl = Controller(ocp, FailingBackend(make_backend("rti", ocp, {"compile": False}), first=31))
    if rates is not None:
        ctrl.brake = Brake(ocp, rates=rates)
    chosen = set()
    plant = Plant(paper1.system)
    cs, env = ocp.current_state_set, ocp.current_state_set.env0
    x = paper1.x0.copy()
    m = paper1.system.m
    worst = np.inf
    for k in range(70):
        info = ctrl.step(x)
        assert np.all(info.u >= ocp.u_lower - 1e-12) and np.all(info.u <= ocp.u_upper + 1e-12)
        assert info.fallback == (k >= 30)
        if info.fallback:
            assert info.diagnosis["status"] == "forced failure" and "brake" in info.diagnosis
            chosen.add(info.diagnosis["brake"]["by"])
        _, xs = plant.step(x, info.u, 0.1 * k, 0.1)
        g = np.array([cs(xi, env) for xi in xs])
        clearance = g[
            :, [i for i, kind in enumerate(cs.kinds) if "obstacle" in kind or kind == "agent-agent"]
        ]
        worst = min(worst, float(clearance.min()))
        x = xs[-1]
    assert worst > 0
    assert np.linalg.norm(x[m : 2 * m]) < 0.05  # at rest after 4 s of braking
    assert by <= chosen


def closed_loop_margins(c, ctrl, samples: int) -> tuple[np.ndarray, list]:
    """The smallest relative margin of every state constraint over each sample on the plant
    (10 recorded points each), and the StepInfo of every sample."""
    from coopmpc.simulation import Plant

    plant = Plant(c.system)
    cs, env = ctrl.ocp.current_state_set, ctrl.ocp.current_state_set.env0
    x, margins, infos = c.x0.copy(), [], []
    for k in range(samples):
        info = ctrl.step(x)
        _, xs = plant.step(x, info.u, 0.1 * k, 0.1)
        margins.append(min(float(np.nanmin(cs.margins(cs(xi, env)))) for xi in xs))
        infos.append(info)
        x = xs[-1]
    return np.array(margins), infos


@pytest.mark.parametrize("check_stop", [False, True], ids=["unchecked", "checked"])
def test_a_checked_stop_is_there_when_the_solves_fail(paper1, check_stop):
    """From t = 3 s every solve fails, and the brake has a single rate, 1/s, which takes the
    team about 8 s to rest (and no braking OCP). Unchecked, the plans before drove where that
    stop crosses a bound; checked (``check_stop``), every plan whose next state had no stop
    that comes to rest within 10 s inside every bound was refused and the team braked
    instead (its stops bounded, as ``check_stop``'s are), so when the solves fail the stop
    keeps every bound on the plant."""
    ocp = paper1.ocp()
    backend = FailingBackend(make_backend("rti", ocp, {"compile": False}), first=31)
    ctrl = Controller(ocp, backend, check_stop=check_stop)
    ctrl.brake = Brake(ocp, rates=(1.0,), rest_within=10.0, bounded=check_stop)
    ctrl.brake.planned_stop = lambda x, stop, rate: None
    margins, infos = closed_loop_margins(paper1, ctrl, 60)
    refused = [i for i in infos if "refused" in i.diagnosis]
    if not check_stop:
        assert margins.min() < 0 and not refused
        return
    assert margins.min() > 0
    assert refused and all(i.fallback and not i.success for i in refused)
    assert all("refused: no stop" in i.diagnosis["status"] for i in refused)
    assert sum(not i.fallback for i in infos[:30]) >= 5  # the team did move


def test_stop_after_needs_a_stop_that_comes_to_rest(paper1):
    """Holding at rest leaves a state at rest, a stop in itself. Moving at 0.5 m/s, inside
    the speed bounds, the stop at 4/s comes to rest in time; a rate of 0.02/s does not come
    to rest within ``rest_within`` and is no stop. A state already beyond a bound (2.5 m/s
    against 1 m/s) is not checked: it counts as kept, with that bound named."""
    ocp = paper1.ocp()
    brake = Brake(ocp)
    kept, nearest, margin = brake.stop_after(paper1.x0, np.asarray(ocp.u_hold, float))
    assert kept and margin >= 0 and nearest in ocp.current_state_set.names
    x = fast_state(paper1, 0.5)
    assert brake.stop_after(x, brake.law(x, 4.0))[0]
    assert not Brake(ocp, rates=(0.02,)).stop_after(x, brake.law(x, 0.02))[0]
    x = fast_state(paper1, 2.5)
    kept, nearest, margin = brake.stop_after(x, brake.law(x, 4.0))
    assert kept and margin < 0 and "speed bound" in nearest


def test_a_fallback_is_diagnosed_in_the_result(paper1):
    """A solver that never finishes in time (a 0.1 ms limit): every sample brakes, the team stays
    at rest, and the result names the first failure with the solver's status and the nearest
    constraints; the metrics say so in one line."""
    import coopmpc
    from coopmpc.analysis import compute_metrics

    problem = coopmpc.build(paper1.scenario.with_changes({"controller.time_limit": 1e-4}))
    result = coopmpc.simulate(problem, solver="ipopt", duration=0.3)
    assert result.fallback.all() and len(result.meta["diagnosis"]) == 3
    first = result.meta["diagnosis"][0]
    assert first["kind"] == "fallback" and "WallTime" in first["status"] and first["brake"]["rate"] > 0
    m = compute_metrics(result)
    assert m.first_failure.startswith("first fallback at t = 0.0 s: Maximum_WallTime_Exceeded; nearest: ")
    assert m.violation_points == 0
    v = result.object_velocity
    assert np.abs(v).max() < 1e-6  # it started at rest, and braking keeps it there


def test_a_stalled_plant_ends_the_run_with_a_reason(paper1, monkeypatch):
    """The plant's integration stalls (here: allowed 10 evaluations of f for a sample): the run
    stops at once, keeps the samples done and says where it stalled and what was nearest."""
    import coopmpc
    from coopmpc import simulation

    original = simulation.Plant.__init__

    def stingy(self, *args, **kwargs):
        original(self, *args, **kwargs)
        self.max_evaluations = 10

    monkeypatch.setattr(simulation.Plant, "__init__", stingy)
    result = coopmpc.simulate(paper1.problem, solver="rti", duration=0.3)
    assert not result.complete and result.meta["samples_done"] == 0
    assert "plant integration stalled at t = 0.0" in result.meta["status"]
    assert "nearest constraints:" in result.meta["status"]


def test_casadi_warnings_are_counted_by_kind_not_printed(capsys):
    import sys

    import casadi as ca

    from coopmpc.simulation import CasadiWarnings

    x = ca.MX.sym("x")
    solver = ca.nlpsol(
        "s",
        "ipopt",
        {"x": x, "f": ca.log(x) ** 2},
        {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"},
    )
    with CasadiWarnings() as warned:
        warned.t = 1.5
        for _ in range(3):
            solver(x0=-1.0)
        for index in (7876, 5964):  # as CasADi prints them, numbers differing
            print(
                f'CasADi - 2026-12-21 09:59:32 WARNING("ocp:nlp_jac_g failed: Inf detected for output '
                f'jac_g_x, at nonzero index {index} (row 445, col 662).") [.../oracle_function.cpp:411]',
                file=sys.stderr,
            )
        for _ in range(2):
            print(
                'CasADi - 2026-12-21 09:59:30 WARNING("Failed to calculate multipliers") [...]',
                file=sys.stderr,
            )
        print('CasADi - 2026-12-21 11:11:31 WARNING("KeyboardInterruptException") [...]', file=sys.stderr)
        print("other output", file=sys.stderr)
    err = capsys.readouterr().err
    nan = warned.kinds["NaN in a model evaluation"]
    assert nan.count >= 3 and "NaN detected" in nan.first and nan.t_first == 1.5
    assert warned.kinds["Inf in a model evaluation"].count == 2
    assert warned.kinds["Failed to calculate multipliers"].count == 2
    assert "CasADi" not in err and "other output" in err
    summary = warned.summary()
    assert len(summary) == 3 and summary[0].startswith(
        f"CasADi reported NaN in a model evaluation {nan.count} times"
    )
    assert 'CasADi warned "Failed to calculate multipliers" 2 times, first at t = 1.5 s' in summary[2]
    assert warned.record()["Failed to calculate multipliers"]["count"] == 2
    assert "KeyboardInterruptException" not in warned.kinds  # the run reports its interrupt itself


def test_prediction_error_margin_is_nil_for_a_perfect_model_and_learns_a_heavier_object(paper1):
    """With the plant equal to the model the one-step prediction error is the RK4 prediction's
    integration error; with the object 30 % heavier in the plant, the speed rows' margin is
    many times that: what the prediction misses. Compiled (as with a compiling back-end), the
    margin is the one of CasADi's VM."""
    from coopmpc.constraints import bound_scale
    from coopmpc.controller import PredictionErrorMargin
    from coopmpc.simulation import Plant

    ocp = paper1.ocp()
    u = ocp.u_hold + 2.0  # accelerate
    margins = {}
    for name, theta in (("model", None), ("heavier", ocp.situation.theta.copy())):
        if theta is not None:
            theta[0] *= 1.3
        plant = Plant(paper1.system, theta=theta)
        margin = PredictionErrorMargin(ocp)
        compiled = PredictionErrorMargin(ocp, compile=True, wait_for_compiler=True)
        x = paper1.x0.copy()
        prior = margin.observe(x)  # nothing to compare with yet: 5 % of every bound
        np.testing.assert_allclose(prior, 0.05 * bound_scale(ocp.state_set.lower, ocp.state_set.upper))
        for k in range(3):
            margin.applied(x, u)
            compiled.applied(x, u)
            x = plant.step(x, u, 0.1 * k, 0.1)[1][-1]
            margins[name] = margin.observe(x)
            np.testing.assert_allclose(compiled.observe(x), margins[name], rtol=1e-9, atol=1e-12)
    speed = [i for i, kind in enumerate(ocp.state_set.kinds) if kind == "velocity"]
    assert margins["model"].max() < 2e-3  # RK4, 2 substeps of 0.05 s, accelerating at u_max / 3
    assert margins["heavier"][speed].max() > 10 * margins["model"][speed].max()


def test_the_margin_is_its_formula_over_a_full_window_prepared_or_not(paper1):
    """Over more samples than its window, the margin is factor * (the window's largest errors
    + the growth of the last) with e from its definition (clearances relative to 1 + h), and the
    same whether its prediction was made before the measurement (``predict``) or at it."""
    from coopmpc.constraints import COLLISION_KINDS, obstacle_env
    from coopmpc.controller import PredictionErrorMargin
    from coopmpc.simulation import Plant

    ocp = paper1.ocp()
    theta = ocp.situation.theta.copy()
    theta[0] *= 1.3
    plant = Plant(paper1.system, theta=theta)
    window, factor = 3, 2.0
    prepared, lazy = (PredictionErrorMargin(ocp, factor, window) for _ in range(2))
    s = ocp.situation
    env = obstacle_env(s.obstacle_center, s.obstacle_shape)
    near = np.array([k in COLLISION_KINDS for k in ocp.state_set.kinds])
    rng = np.random.default_rng(5)
    x, errors = paper1.x0.copy(), []
    for margin in (prepared, lazy):
        margin.observe(x)  # the prior
    for k in range(8):
        u = ocp.u_hold + rng.uniform(-2.0, 2.0, len(ocp.u_hold))
        for margin in (prepared, lazy):
            margin.applied(x, u)
        prepared.predict()
        predicted = np.array(ocp.state_set(np.array(ocp.F(x, u, s.theta)[0]).ravel(), env)).ravel()
        x = plant.step(x, u, 0.1 * k, 0.1)[1][-1]
        g = np.array(ocp.state_set(x, env)).ravel()
        e = np.abs(g - predicted)
        e[near] /= 1 + np.maximum(g[near], 0)
        errors.append(e)
        growth = np.maximum(e - errors[-2], 0) if k else e
        expected = factor * (np.max(errors[-window:], axis=0) + growth)
        np.testing.assert_allclose(prepared.observe(x), expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(lazy.observe(x), expected, rtol=1e-9, atol=1e-12)
    assert len(errors) > 2 * window


def test_a_margin_larger_than_the_room_keeps_half_of_every_row(paper1):
    """However large the observed prediction error, the tightened bounds keep half of a
    two-sided row's interval and half of a one-sided row's bound size (then the slacks,
    not an empty interval, take what the plant does beyond them)."""
    from coopmpc.constraints import MAX_STATE_MARGIN, bound_scale, margin_cap

    ocp = paper1.ocp()
    cs = ocp.state_set
    lo0, hi0 = ocp._state_bounds(0.0)
    ocp.set_parameters(state_margin=np.full(len(cs.lower), 1e6))
    lo, hi = ocp._state_bounds(0.0)
    two = np.isfinite(cs.lower) & np.isfinite(cs.upper)
    assert two.any() and (~two).any()  # paper-1 has both kinds of rows
    np.testing.assert_allclose((hi - lo)[two], (1 - MAX_STATE_MARGIN) * (cs.upper - cs.lower)[two])
    one = ~two & np.isfinite(cs.lower)
    np.testing.assert_allclose((lo - lo0)[one], MAX_STATE_MARGIN * bound_scale(cs.lower, cs.upper)[one])
    np.testing.assert_array_equal(margin_cap(np.array([-1.0]), np.array([1.0])), [MAX_STATE_MARGIN])
    # a small margin is taken as it is
    ocp.set_parameters(state_margin=np.full(len(cs.lower), 1e-3))
    lo, hi = ocp._state_bounds(0.0)
    np.testing.assert_allclose(lo[two], lo0[two] + 1e-3)
