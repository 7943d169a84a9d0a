"""Metrics audit every recorded point; plots are written."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import case

from coopmpc import simulate
from coopmpc.analysis import compute_metrics, format_metrics
from coopmpc.analysis.plots import plot_result
from coopmpc.result import Result


@pytest.fixture(scope="module")
def scenario():
    return case("paper-1")


@pytest.fixture(scope="module")
def result(scenario):
    return simulate(scenario.problem, duration=0.3)


def test_metrics_of_a_short_run(result):
    m = compute_metrics(result)
    assert m.complete and not m.converged  # 0.3 s is far too short to reach the goal
    assert not m.ok
    assert m.violation_points == 0 and m.fallbacks == 0
    assert m.max_abs_u <= 10
    assert set(m.min_clearance) == {
        "agent1 / sphere",
        "agent2 / sphere",
        "object / sphere",
        "agent1 / agent2",
    }
    assert all(v > 0 for v in m.min_clearance.values())
    assert m.max_grasp_residual < 1e-8
    text = format_metrics(m)
    assert "NOT OK" in text and "min clearance agent1 / sphere" in text


def test_a_collision_between_samples_is_caught(result):
    """Move the obstacle onto agent 1's body at one recorded point between two samples."""
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    k = 15  # between samples 1 and 2
    arrays["obstacle_center"][k, 0] = arrays["body_center"][k, 0]
    m = compute_metrics(Result(arrays, result.meta))
    assert m.violations.get("collision agent1 / sphere", 0) >= 1
    assert m.min_clearance["agent1 / sphere"] < 0
    assert m.violation_points >= 1 and not m.ok


def test_bound_violation_is_counted(result):
    """A recorded state beyond a joint bound (agent1.a1 past pi/2 - 0.05) at one point."""
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    row = result.meta["constraint_names"].index("agent1.a1 joint bound")
    arrays["constraint"][7, row] = 1.6
    m = compute_metrics(Result(arrays, result.meta))
    assert m.violations["agent1.a1 joint bound"] == 1 and m.violation_points == 1


def test_input_beyond_its_bound_is_counted(result):
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    arrays["u"][1, 0] = 10.5
    assert compute_metrics(Result(arrays, result.meta)).u_bound_violations == 1


def test_goal_reached_counts_as_converged(result):
    """A result that sits at the goal converges at its first point."""
    arrays = dict(result.arrays)
    arrays["x"] = np.tile(result.x_des[0], (len(arrays["t"]), 1))
    m = compute_metrics(Result(arrays, result.meta))
    assert m.converged and m.time_to_converge == 0.0


def test_plots_are_written(result, tmp_path):
    paths = plot_result(result, tmp_path)
    names = {p.name for p in paths}
    assert {
        "object_errors.png",
        "object_velocities.png",
        "agent1_errors.png",
        "agent2_inputs.png",
        "clearance.png",
        "paths_top.png",
        "paths_side.png",
    } <= names
    assert all(p.stat().st_size > 10_000 for p in paths)
