"""Metrics audit every recorded point; plots are written."""

from __future__ import annotations

import numpy as np
import pytest

from coopmpc.analysis import compute_metrics, format_metrics
from coopmpc.analysis.plots import plot_result
from coopmpc.result import Result
from coopmpc.scenario import load_scenario
from coopmpc.simulate import simulate


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper-1")


@pytest.fixture(scope="module")
def result(scenario):
    return simulate(scenario, duration=0.3)


def test_metrics_of_a_short_run(result, scenario):
    m = compute_metrics(result, scenario)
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


def test_a_collision_between_samples_is_caught(result, scenario):
    """Move the obstacle onto agent 1's body at one recorded point between two samples."""
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    k = 15  # between samples 1 and 2
    arrays["obstacle_center"][0] = arrays["body_center"][k, 0]
    m = compute_metrics(Result(arrays, result.meta), scenario)
    assert m.violations.get("collision agent1 / sphere", 0) >= 1
    assert m.min_clearance["agent1 / sphere"] < 0
    assert m.violation_points >= 1 and not m.ok


def test_bound_violation_is_counted(result, scenario):
    arrays = {k: v.copy() for k, v in result.arrays.items()}
    arrays["x"][7, 8 + 2] = 1.6  # agent1.a1 beyond its upper bound pi/2 - 0.05
    m = compute_metrics(Result(arrays, result.meta), scenario)
    assert m.violations["agent1.a1 joint bound"] == 1


def test_goal_reached_counts_as_converged(scenario):
    """A result that sits at the goal converges at its first point."""
    x = scenario.x_des()
    arrays = {k: v for k, v in simulate(scenario, duration=0.1).arrays.items()}
    arrays["x"] = np.tile(x, (len(arrays["t"]), 1))
    m = compute_metrics(Result(arrays, {"complete": True, "status": "complete"}), scenario)
    assert m.converged and m.time_to_converge == 0.0


def test_plots_are_written(result, scenario, tmp_path):
    paths = plot_result(result, tmp_path, scenario)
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
