"""The NMPC loop: warm start and the fallback to the shifted previous plan."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import case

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


def test_failed_solve_applies_the_shifted_previous_plan(ocp):
    backend = ScriptedBackend(ocp, fail_on={2, 3})
    ctrl = Controller(ocp, backend)
    x = X0
    first = ctrl.step(x)
    assert first.success and not first.fallback
    _, U = ocp.layout.unpack(ctrl.plan)
    second, third = ctrl.step(x), ctrl.step(x)
    assert second.fallback and third.fallback
    np.testing.assert_allclose(second.u, U[1])
    np.testing.assert_allclose(third.u, U[2])
    fourth = ctrl.step(x)
    assert fourth.success and not fourth.fallback


def test_fallback_switches_to_the_terminal_controller_once_the_plan_is_exhausted(ocp):
    backend = ScriptedBackend(ocp, fail_on=set(range(2, 10)))
    ctrl = Controller(ocp, backend)
    x = X0
    ctrl.step(x)
    _, U = ocp.layout.unpack(ctrl.plan)
    infos = [ctrl.step(x) for _ in range(6)]
    np.testing.assert_allclose(infos[ocp.N - 2].u, U[-1])
    np.testing.assert_allclose(infos[-1].u, ocp.terminal_input(x))
    lo, hi = ocp.lbw[ocp.layout.u_index(0)], ocp.ubw[ocp.layout.u_index(0)]
    assert np.all(infos[-1].u >= lo) and np.all(infos[-1].u <= hi)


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
