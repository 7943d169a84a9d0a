"""The NMPC loop: warm start, and braking when a solve fails."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import case

from coopmpc.braking import Brake, Followed
from coopmpc.controller import Controller
from coopmpc.solvers import Solution, make_backend

X0 = case("paper-1").x0


@pytest.fixture(scope="module")
def ocp():
    return case("paper-1").ocp()


class ScriptedBackend:
    """Wraps IPOPT; fails (or returns NaN) on the calls listed."""

    name = "scripted"
    options: dict = {}

    def __init__(self, ocp, fail_on=(), nan_on=()):
        self.inner = make_backend("ipopt", ocp)
        self.fail_on, self.nan_on, self.calls, self.guesses = set(fail_on), set(nan_on), 0, []

    def solve(self, x0, w_guess, lam_guess):
        self.calls += 1
        self.guesses.append(w_guess.copy())
        if self.calls in self.fail_on:
            return Solution(w_guess, np.zeros(1), False, "Infeasible_Problem_Detected", 3, 0.01, np.nan)
        sol = self.inner.solve(x0, w_guess, lam_guess)
        if self.calls in self.nan_on:
            sol.w = np.full_like(sol.w, np.nan)
        return sol


def test_failed_solve_brakes_and_the_next_success_takes_over(ocp):
    """A failed solve is not applied: the controller brakes (inputs in U, no plan of its own),
    keeps the last plan as the warm start, and applies the next successful solve."""
    backend = ScriptedBackend(ocp, fail_on={2, 3})
    ctrl = Controller(ocp, backend)
    x = X0
    first = ctrl.step(x)
    assert first.success and not first.fallback
    plan = ctrl.plan.copy()
    second, third = ctrl.step(x), ctrl.step(x)
    assert second.fallback and third.fallback and not second.success
    np.testing.assert_allclose(ctrl.plan, plan)  # the failed solves left the plan alone
    brake = Brake(ocp).choose(x)
    np.testing.assert_allclose(second.u, brake.u)
    assert second.diagnosis["brake"]["rate"] == brake.rate
    lo, hi = ocp.lbw[ocp.layout.u_index(0)], ocp.ubw[ocp.layout.u_index(0)]
    assert np.all(second.u >= lo) and np.all(second.u <= hi)
    fourth = ctrl.step(x)
    assert fourth.success and not fourth.fallback


def test_the_warm_start_after_a_plan_older_than_the_horizon_is_the_cold_start(ocp):
    backend = ScriptedBackend(ocp, fail_on=set(range(2, 10)))
    ctrl = Controller(ocp, backend)
    x = X0
    ctrl.step(x)
    for _ in range(ocp.N + 1):
        ctrl.step(x)
    np.testing.assert_allclose(backend.guesses[-1], ocp.initial_guess(x))


def test_terminal_controller_is_the_holding_wrench_at_the_goal(ocp):
    np.testing.assert_allclose(ocp.terminal_input(ocp.x_des), np.clip(ocp.u_hold, -10, 10), atol=1e-12)


def test_non_finite_solution_is_never_applied(ocp):
    backend = ScriptedBackend(ocp, nan_on={1})
    ctrl = Controller(ocp, backend)
    info = ctrl.step(X0)
    assert info.fallback and np.all(np.isfinite(info.u))
    lo, hi = ocp.lbw[ocp.layout.u_index(0)], ocp.ubw[ocp.layout.u_index(0)]
    assert np.all(info.u >= lo) and np.all(info.u <= hi)


def test_warm_start_is_the_shifted_solution(ocp):
    backend = ScriptedBackend(ocp)
    ctrl = Controller(ocp, backend)
    x = X0
    ctrl.step(x)
    plan = ctrl.plan.copy()
    ctrl.step(x)
    np.testing.assert_allclose(backend.guesses[1], ocp.shifted_guess(plan, x))


def test_when_no_stop_keeps_the_bounds_the_best_next_sample_is_applied(ocp):
    """The object moving at 1.6 m/s, past the bases' speed bound of 1 m/s: no braking rate
    slows it inside the bound within the next sample. Then the candidate whose next sample
    stays furthest inside (or least outside) is applied, the failed plan's first input
    (here: holding) among them."""
    m = ocp.system.m
    x = X0.copy()
    x[m] = 1.6
    brake = Brake(ocp)
    u_plan = np.clip(ocp.u_hold, ocp.u_lower, ocp.u_upper)
    firsts = [brake._interval(x, brake.law(x, rate), 0.0)[1] for rate in brake.rates]
    assert max(firsts) < 0  # every stop crosses a bound at once
    firsts.append(brake._interval(x, u_plan, 0.0)[1])
    chosen = brake.choose(x, u_plan)
    assert np.isclose(chosen.margin, max(firsts))
    assert (chosen.rate == 0.0) == (int(np.argmax(firsts)) == len(brake.rates))
    assert brake.choose(X0, u_plan).rate > 0  # at rest a stop keeps every bound: it brakes


def test_among_admissible_stops_the_one_keeping_the_bounds_longest_is_chosen(ocp, monkeypatch):
    """Random paper-2 scenes braked with the stop whose worst margin was least bad, though it
    crossed a bound sooner than another; an arm then met its joint bound within samples.
    A stop that keeps every bound all the way wins by its margin; when none does (and the
    braking OCP finds no stop either), the one that keeps them longest."""
    brake = Brake(ocp, rates=(0.5, 1.0, 2.0))
    monkeypatch.setattr(brake, "planned_stop", lambda x, stop, rate: None)

    def predicted(stops):  # rate: (worst margin, its row, first sample's margin, samples inside)
        held = np.clip(ocp.u_hold, ocp.u_lower, ocp.u_upper)[None]
        return lambda x, rate: Followed(X0[None], held, *stops[rate])

    late_but_deep = {0.5: (-0.5, 0, 0.1, 12), 1.0: (-0.05, 1, 0.1, 2), 2.0: (-0.2, 2, -0.1, 20)}
    monkeypatch.setattr(brake, "predict", predicted(late_but_deep))
    assert brake.choose(X0).rate == 0.5  # 2.0 keeps them longer but not its first sample
    steps = int(round(brake.horizon / ocp.h))
    all_the_way = {0.5: (0.02, 0, 0.1, steps), 1.0: (0.05, 1, 0.1, steps), 2.0: (-0.01, 2, 0.2, 5)}
    monkeypatch.setattr(brake, "predict", predicted(all_the_way))
    assert brake.choose(X0).rate == 1.0


def test_the_compiled_warm_start_is_the_virtual_machines(ocp):
    """With a compiling back-end, the controller extends the shifted plan through the compiled
    model sample (the brake's stop interval): the same warm start as the OCP's F in the VM."""
    backend = ScriptedBackend(ocp)
    backend.options = {"compile": True, "wait_for_compiler": True}
    ctrl = Controller(ocp, backend)
    assert [fn.class_name() for fn in ctrl.brake.compiled] == ["External"]
    x = X0
    ctrl.step(x)
    plan = ctrl.plan.copy()
    ctrl.step(x)
    np.testing.assert_allclose(backend.guesses[1], ocp.shifted_guess(plan, x), rtol=0, atol=1e-12)
    assert not np.array_equal(backend.guesses[1][-ocp.layout.nx :], plan[-ocp.layout.nx :])
