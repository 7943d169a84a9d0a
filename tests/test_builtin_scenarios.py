"""The built-in scenarios beyond the paper: URDF robots, 6-DOF objects, redundant agents.

Each validates (grasps, bounds, clearances at start and goal), its coupled model
passes the physics checks that hold for any team (M~ SPD, M~_dot - 2 C~ skew,
energy balance, grasp kept along f), and a short closed loop of it runs with no
constraint violated at any recorded point. The full runs (convergence) are
docs/scenarios.md's and docs/benchmarks.md's, measured with ``coopmpc run``.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from helpers import (
    Case,
    assert_drawn_and_reported,
    assert_f_jacobian_matches_finite_differences,
    assert_skew,
    assert_spd,
    consistent_state,
    missing,
    time_derivative,
)

from coopmpc import simulate
from coopmpc.analysis.metrics import compute_metrics
from coopmpc.robots import resolve_urdf
from coopmpc.scenario import load_scenario

NEW = ["ground-4-3d", "aerial-2-bar", "tiago-3-table"]
URDFS = {
    "aerial-2-bar": "package://hextilt_description/urdf/hextilt_flying_arm_5.urdf",
    "tiago-3-table": "package://tiago_description/robots/tiago_no_hand.urdf",
}


@pytest.fixture(scope="module", params=NEW)
def scenario(request):
    if request.param in URDFS:
        try:
            resolve_urdf(URDFS[request.param], Path.cwd())
        except FileNotFoundError:
            missing("example-robot-data is not installed (pip install coopmpc[robots])")
    return Case(load_scenario(request.param))


def test_scenario_is_six_dof_and_described(scenario):
    assert scenario.task == ["x", "y", "z", "phi", "theta", "psi"]
    assert scenario.description and scenario.notes
    assert len(scenario.obstacles) >= 1


def test_coupled_model_physics(scenario, rng):
    """M~ SPD, M~_dot - 2 C~ skew, dE/dt = (G v_O)^T u and d/dt grasp residual = 0 at consistent states."""
    sy = scenario.system
    x, u = sy.x_sym, sy.u_sym
    m = sy.m
    M, C, _, G, _ = sy.coupled(x)
    f = sy.f(x, u)
    fn = ca.Function(
        "checks",
        [x, u],
        [
            M,
            time_derivative(M, x, f) - 2 * C,
            ca.jtimes(sy.energy(x), x, f),
            (G @ x[m : 2 * m]).T @ u,
            ca.jtimes(sy.grasp_residual(x), x, f),
        ],
    )
    u_max = scenario.problem.situation.limits.u_max
    for _ in range(3):
        xs, residual = consistent_state(scenario, rng, pose_step=0.05)
        assert residual < 1e-10
        us = rng.uniform(-u_max, u_max)
        M_, K, dE, power, dr = (np.array(v) for v in fn(xs, us))
        assert_spd(M_, "M~")
        assert_skew(K, 1e-8 * max(1.0, np.abs(K).max()), "M~_dot - 2 C~")
        assert dE.item() == pytest.approx(power.item(), rel=1e-8, abs=1e-8)
        np.testing.assert_allclose(dr.ravel(), 0, atol=1e-9)


def test_f_jacobian_of_the_implicit_form_against_finite_differences(scenario, rng):
    """Redundant agents (weighted resolution) and 6-DOF objects: the Jacobian the OCP's derivatives
    use, against central differences of f."""
    sy = scenario.system
    u_max = scenario.problem.situation.limits.u_max
    xs, residual = consistent_state(scenario, rng, pose_step=0.05)
    assert residual < 1e-10
    theta = np.array(sy.theta_nominal) * rng.uniform(0.7, 1.3, len(sy.theta_nominal))
    assert_f_jacobian_matches_finite_differences(sy, xs, rng.uniform(-u_max, u_max), theta)


def test_short_closed_loop_keeps_every_constraint(scenario, tmp_path):
    result = simulate(scenario.problem, duration=3 * scenario.controller.h, out_dir=tmp_path)
    assert result.meta["complete"]
    m = compute_metrics(result)
    assert m.violation_points == 0, m.violations
    assert m.u_bound_violations == 0
    assert m.fallbacks == 0
    assert m.max_grasp_residual < 1e-6
    assert_drawn_and_reported(result, tmp_path)


def test_theta_is_bounded_for_the_object_and_every_floating_base(scenario):
    """Problem 1, items 4-5: |theta| <= theta_max keeps every Euler-angle Jacobian invertible."""
    names = scenario.state_set.names
    expected = ["object theta"] + [f"{a.name} base theta" for a in scenario.agents if "theta" in a.base.dofs]
    for name in expected:
        k = names.index(name)
        assert scenario.state_set.upper[k] == scenario.theta_max < np.pi / 2
